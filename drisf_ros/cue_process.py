"""The cue stage in a child process: the next pair's cues computed on the other core while this
pair solves (SceneFlowPipeline's ``cue_worker='process'``).

One spawned child builds its own pipeline from the parent's configuration (the same providers,
so the same cues) and answers one request at a time over one duplex pipe, the arrays of both
ways in shared memory (:mod:`drisf_ros.shared_channel`). A provider's error
comes back and is raised by the future's ``result()``; a child that dies makes ``result()`` raise
:class:`CueProcessLost`. Nothing in the parent can wait for a dead child for good: there is no
queue feeder thread (``concurrent.futures.ProcessPoolExecutor`` has one, and on Python 3.11 its
shutdown after a killed worker could block forever).
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Any

from drisf_ros.shared_channel import SharedChannel

__all__ = ['CueProcess', 'CueProcessLost']


class CueProcessLost(RuntimeError):
    """The cue process ended (killed, out of memory) before it answered."""


def _serve(conn: Any, config: Any, to_child: Any = None, to_parent: Any = None) -> None:
    """The child: build the pipeline, then answer (frame0, frame1, ego_prior, sparse_ego) requests until None or EOF."""
    import cv2

    conn = SharedChannel.attach(conn, to_child, to_parent)

    cv2.setNumThreads(1)  # one core for this stage; the solve stage has the other
    from drisf_ros.pipeline import SceneFlowPipeline

    pipeline, failure = None, None
    try:
        pipeline = SceneFlowPipeline(replace(config, cue_worker='thread'))
    except Exception as err:  # noqa: BLE001 - every request gets it back
        failure = err
    try:
        conn.send(('ready', None))  # (a failure to build is every request's answer)
    except (EOFError, OSError):
        return
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        try:
            if pipeline is None:
                raise failure  # type: ignore[misc]
            reply: tuple[str, Any] = ('ok', pipeline._resized_cues(*request))
        except Exception as err:  # noqa: BLE001 - raised in the parent, as it would be there
            reply = ('error', err)
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return
        except Exception as err:  # noqa: BLE001 - an exception that does not pickle: its text
            conn.send(('error', RuntimeError(f'{type(err).__name__} in the cue process: {reply[1]!r}')))


class CueProcess:
    """A child process computing cues; ``submit(frame0, frame1, ego_prior, sparse_ego)`` returns a Future of the Cues."""

    def __init__(self, config: Any) -> None:
        # spawn: a fresh interpreter (a fork would copy this one's OpenMP and DDS threads).
        context = multiprocessing.get_context('spawn')
        parent_end, child_end = context.Pipe()
        self._conn = SharedChannel.create(parent_end)
        self._process = context.Process(target=_serve, args=(child_end, config, *self._conn.child_arguments()),
                                        name='drisf_cues', daemon=True)
        self._process.start()
        child_end.close()
        # Waits for the child's answer (in recv, without the interpreter lock). Its first task
        # takes the child's word that its pipeline is built, so every request queues behind it.
        self._waiter = ThreadPoolExecutor(max_workers=1, thread_name_prefix='drisf_cue_process')
        self._ready = self._waiter.submit(self._receive_ready)

    def _receive_ready(self) -> None:
        try:
            kind, _ = self._conn.recv()
        except (EOFError, OSError) as err:
            self._process.join(timeout=1.0)
            msg = f'the cue process (pid {self.pid}) ended while starting, exit code {self._process.exitcode}'
            raise CueProcessLost(msg) from err
        if kind != 'ready':
            msg = f'the cue process (pid {self.pid}) answered {kind!r} before it was ready'
            raise CueProcessLost(msg)

    def wait_ready(self, timeout: float | None = None) -> None:
        """Block until the child has started and built its pipeline (imports, models); raises
        :class:`CueProcessLost` if it ended first, TimeoutError after ``timeout`` s."""
        self._ready.result(timeout)

    @property
    def pid(self) -> int | None:
        return self._process.pid

    def submit(self, frame0: Any, frame1: Any, ego_prior: Any = None, sparse_ego: bool = True) -> Future:
        return self._waiter.submit(self._call, frame0, frame1, ego_prior, sparse_ego)

    def _call(self, frame0: Any, frame1: Any, ego_prior: Any, sparse_ego: bool) -> Any:
        self._ready.result()  # done (this thread ran it first); a child lost while starting raises here
        try:
            self._conn.send((frame0, frame1, ego_prior, sparse_ego))
            kind, value = self._conn.recv()
        except (EOFError, OSError) as err:
            self._process.join(timeout=1.0)
            msg = f'the cue process (pid {self.pid}) ended, exit code {self._process.exitcode}'
            raise CueProcessLost(msg) from err
        if kind == 'error':
            raise value
        return value

    def shutdown(self, wait: bool = True) -> None:
        """End the child; ``wait``: let a request in flight finish first."""
        if wait:
            self._waiter.shutdown(wait=True)
        try:
            self._conn.send(None)
        except (EOFError, OSError):
            pass
        self._conn.close()  # a waiter still in recv gets an error, not a hang
        self._waiter.shutdown(wait=False, cancel_futures=True)
        self._process.join(timeout=5.0 if wait else 0.5)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=5.0)
        self._conn.release()
