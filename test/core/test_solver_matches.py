"""Sparse correspondences rescue an object whose dense flow is garbage (large motion)."""

import numpy as np
import torch

from drisf_ros.core.solver import SolverConfig, solve_frame
from drisf_ros.synthetic import make_pair

from solver_scenes import cues_from_pair, motion_errors, pixel_counts


def test_matches_recover_a_car_whose_dense_flow_failed():
    pair = make_pair(width=640, height=192, seed=2, n_cars=4, car_distance=(10.0, 22.0))
    counts = pixel_counts(pair)
    car = max((i for i in counts if i and i not in pair.parked_ids), key=lambda i: counts[i])
    cues = cues_from_pair(pair)
    rng = np.random.default_rng(0)
    on_car = pair.instances == car
    # What small-window dense flow does on a fast car: noise of tens of pixels.
    flow = cues['flow'].numpy().copy()
    flow[on_car] = rng.uniform(-20.0, 20.0, flow[on_car].shape)
    cues['flow'] = torch.as_tensor(flow)
    v, u = np.nonzero(on_car & ~pair.occluded)
    pick = rng.choice(len(u), size=80, replace=False)
    u0, v0 = u[pick].astype(float), v[pick].astype(float)
    gt = pair.flow[v[pick], u[pick]]
    matches = torch.as_tensor(np.stack([u0, v0, u0 + gt[:, 0], v0 + gt[:, 1]], axis=-1))
    config = SolverConfig()
    without = motion_errors(solve_frame(config=config, **cues), pair)[car]
    with_matches = motion_errors(solve_frame(config=config, matches=matches, **cues), pair)[car]
    assert with_matches[0] < 0.05 and np.degrees(with_matches[1]) < 0.5, with_matches
    assert without[0] > 5 * with_matches[0], (without, with_matches)
