"""Backends for testing the pipeline's failure handling. Not for real runs.

`CrashTestBackend` (metric_depth backend `crashtest`): a constant metric depth
(`options.depth_m`, default 3 m), except that an image whose top-left pixel equals
`options.crash_marker` (default magenta) kills the worker process outright — `os._exit`, as a
segfault in a native model library would — so tests can check that Ray restarts the actor and
the pipeline isolates and records that one image.
With `options.depth_m_env` naming an environment variable, the depth is read from that variable
in the worker (tests check that a stage's `runtime_env` reaches its actors). With
`options.raise_env` naming one that is set in the worker, every model call raises a RuntimeError
with its value, as a GPU left in an error state does (tests of `ray.max_error_streak`); being read
from the environment, the fault comes and goes without changing the config. With
`options.poison_file` naming a file that exists when a worker starts, that worker takes the file
(removes it) and every one of its model calls raises, as a process whose GPU context is broken
does; the next worker started finds no file and works (tests of `ray.restart_worker_after`).
`options.starts_file` names a file each worker appends its pid to when it starts.
"""

from __future__ import annotations

import os

import numpy as np


class CrashTestBackend:
    # The `options:` names read below; config load rejects any other key.
    OPTIONS = frozenset({"crash_marker", "depth_m", "depth_m_env", "raise_env", "poison_file", "starts_file"})

    def __init__(self, spec: dict):
        opts = dict(spec.get("options") or {})
        self.marker = np.array(opts.get("crash_marker", [255, 0, 255]), dtype=np.uint8)
        self.depth_m = float(opts.get("depth_m", 3.0))
        if opts.get("depth_m_env"):
            self.depth_m = float(os.environ[opts["depth_m_env"]])
        self.raise_env = opts.get("raise_env")
        if opts.get("starts_file"):
            with open(opts["starts_file"], "a") as f:
                f.write(f"{os.getpid()}\n")
        self.poisoned = False
        if opts.get("poison_file"):
            try:
                os.remove(opts["poison_file"])  # one worker takes it
                self.poisoned = True
            except FileNotFoundError:
                pass

    def infer(self, images: list[np.ndarray], Ks: list) -> list[dict]:
        fault = os.environ.get(self.raise_env) if self.raise_env else None
        if self.poisoned:
            fault = "CUDA error: an illegal memory access was encountered (this process only)"
        if fault:
            raise RuntimeError(fault)
        out = []
        for img in images:
            if np.array_equal(img[0, 0], self.marker):
                os._exit(17)  # no exception, no cleanup: the process is gone
            h, w = img.shape[:2]
            out.append(
                {"depth_metric": np.full((h, w), self.depth_m, np.float32), "valid_metric": np.ones((h, w), bool)}
            )
        return out
