"""``drisf-bench``: solver, cue and end-to-end timing commands (benchmarks, not tests).

    drisf-bench solver [--instances 1 4 16 64] [--points ...] [--breakdown INSTANCES POINTS]
    drisf-bench cues --kitti ROOT [--json FILE]      (per-provider accuracy and time)
    drisf-bench node [--sets N] [--scales 1.0 0.5]   (end-to-end latency and throughput)
    drisf-bench stages [--pairs 10] [--repeats 3] [--profile P]   (per-stage wall and CPU ms, one thread, real frames)
    drisf-bench compare BASELINE [--pairs 10] [--rounds 8]   (this checkout's stages against another's, pair by pair)
    drisf-bench live [--rate 30] [--duration 45] [--runs 5]   (the node as its own process, live input)
    drisf-bench spans [--span 13 17 21] [--sets 600]   (the node's pairing at a fixed span of sets, offline)
    drisf-bench gpu-kit [--out gpu_kit]              (fp16 weights + two KITTI frames for a GPU machine)
    drisf-bench gpu [--kit gpu_kit] [--device cpu --small]   (the GPU profile's check, one JSON; docs/gpu.md)
"""

from __future__ import annotations

import argparse
import sys

from drisf_ros.bench import compare, cues, gpu, gpu_kit, live, node, solver, spans, stages

COMMANDS = {'solver': solver, 'cues': cues, 'node': node, 'stages': stages, 'compare': compare, 'live': live, 'spans': spans, 'gpu': gpu, 'gpu-kit': gpu_kit}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='drisf-bench', description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest='command', required=True)
    for module in COMMANDS.values():
        module.add_parsers(sub)
    args = parser.parse_args(argv)
    return COMMANDS[args.command].run(args)


if __name__ == '__main__':
    sys.exit(main())
