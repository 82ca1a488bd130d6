"""Many twins at once: compiled twins stepped in a thread pool (sweeps, Monte Carlo, maps).

Each scenario runs as its own :class:`~maglev_twin.twin.Twin` on the compiled path
(:mod:`maglev_twin.fast`): ``mj_step`` releases the GIL and the control callback needs none,
so `nthread` threads keep `nthread` cores stepping. A run gives exactly the result it gives
alone (the same kernel on its own MjData; tests check bit equality). Scenarios whose
parameters differ only in gains (control, electronics) and run in the same thread share one
compiled MjModel (a run switches its collision stage on and off, so threads do not share one).

``run_batch`` returns full :class:`~maglev_twin.twin.RunResult` objects; ``run_summaries``
returns only the summaries (the time series are dropped as each run ends, so a large grid does
not hold every trace in memory).

Why not ``mujoco.batch.Batch``: its callbacks must be C functions and it steps one model for
all simulations; this twin needs a per-simulation controller state and lets scenarios differ
in anything (timestep, geometry, events, motor). The thread pool meets the per-twin-step
target (below one bare single mj_step on two cores, see the README's Performance table).
"""

from __future__ import annotations

import copy
import dataclasses
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import mujoco

from ..io.scenario import Scenario
from ..model.parameters import Parameters
from . import mjcf
from .injection import Injection
from .kernel import compile_callback
from .twin import RunResult, Twin


class ModelCache:
    """Compiled MjModels keyed by what the MJCF depends on (not the gains), one per thread:
    each a copy of one compiled model that no run steps (a stepping run switches its model's
    collision stage, so a copy of a model in use could start with the stage off)."""

    def __init__(self) -> None:
        self._compiled: dict[Any, mujoco.MjModel] = {}
        self._models: dict[Any, mujoco.MjModel] = {}
        self._lock = threading.Lock()

    @staticmethod
    def key(p: Parameters, timestep: float) -> Any:
        """Parameters with the control and electronics sections reset: the MJCF ignores them."""
        ref = Parameters()
        return (repr(dataclasses.replace(p, control=ref.control, electronics=ref.electronics)),
                timestep)

    def get(self, p: Parameters, timestep: float) -> mujoco.MjModel:
        """The calling thread's model for `p` and `timestep`."""
        key = self.key(p, timestep)
        mine = (key, threading.get_ident())
        with self._lock:
            model = self._models.get(mine)
            compiled = self._compiled.get(key)
        if model is not None:
            return model
        if compiled is None:
            compiled = mjcf.build_model(p, timestep)
            with self._lock:
                compiled = self._compiled.setdefault(key, compiled)
        with self._lock:
            return self._models.setdefault(mine, copy.copy(compiled))


def _threads(nthread: int | None) -> int:
    """The thread count asked for (None: every core)."""
    return (os.cpu_count() or 1) if nthread is None else nthread


def _map(scenarios: Sequence[Scenario], nthread: int, finish: Callable[[RunResult], Any],
         done: Callable[[], object] | None = None,
         injections: Sequence[Injection | None] | None = None) -> list[Any]:
    if isinstance(nthread, bool) or not isinstance(nthread, int) or nthread < 1:
        raise ValueError(f"nthread: a whole number >= 1 (or None: all cores), got {nthread!r}")
    compile_callback()  # once, before the threads start
    cache = ModelCache()
    inj = [None] * len(scenarios) if injections is None else list(injections)
    if len(inj) != len(scenarios):
        raise ValueError("injections: one per scenario (or None)")

    def one(k: int) -> Any:
        sc = scenarios[k]
        out = finish(Twin(sc, cache.get(sc.params, sc.simulation.timestep), inj[k]).run())
        if done is not None:
            done()
        return out

    if nthread <= 1:
        return [one(k) for k in range(len(scenarios))]
    with ThreadPoolExecutor(max_workers=nthread) as pool:
        futures = [pool.submit(one, k) for k in range(len(scenarios))]
        try:
            return [f.result() for f in futures]
        except BaseException:  # Ctrl-C or a failed run: the runs not started are dropped
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def run_batch(scenarios: Sequence[Scenario], nthread: int | None = 2,
              done: Callable[[], object] | None = None) -> list[RunResult]:
    """Run every scenario on the compiled path, `nthread` at a time (None: all cores).

    Results come back in the order of `scenarios`; each equals ``run_scenario(sc)``.
    `done` is called (from the run's thread) as each run ends, e.g. a progress bar's update.
    """
    return _map(scenarios, _threads(nthread), lambda r: r, done)


def map_runs(scenarios: Sequence[Scenario], finish: Callable[[RunResult], Any],
             injections: Sequence[Injection | None] | None = None,
             nthread: int | None = 2, done: Callable[[], object] | None = None) -> list[Any]:
    """finish(result) of each scenario's run (in order), with an optional test-voltage
    injection per run; each run's arrays are dropped once `finish` returns."""
    return _map(scenarios, _threads(nthread), finish, done, injections)


def run_summaries(scenarios: Sequence[Scenario], nthread: int | None = 2,
                  done: Callable[[], object] | None = None) -> list[dict[str, Any]]:
    """As run_batch, but keep only each run's summary dict (lean for large grids)."""
    return _map(scenarios, _threads(nthread), lambda r: r.summary, done)


__all__ = ["ModelCache", "map_runs", "run_batch", "run_summaries"]
