"""``--search min:<metric>`` / ``max:<metric>``: falsification by CMA-ES instead of sampling.

The ``--vary`` arguments define a box, searched in unit coordinates z in [0, 1]^d: uniform(a,b)
is [a, b], normal(mu,sigma) is mu +- 3 sigma, choice(v1..vk) is categorical (k equal cells of
[0, 1]). CMA-ES (``cma``, ask/tell) starts at the box's centre with step 0.3 (box widths),
population lambda = 4 + 3 ln d, and spends exactly the N runs of ``--runs``: generation after
generation of lambda runs evaluated as one batch on the campaign's backend; a last partial
generation is evaluated without being told; when CMA-ES stops (converged) or the worst case
found has not improved for ``STALL_GENERATIONS`` generations (a plateau: on the cart the margin
3 - |x0_j| at t = 0 is flat along the box's faces), it restarts from a random point with twice
the population (IPOP). One dimension is padded with a dummy coordinate (``cma`` needs two).
Run i keeps the plan's seed i (the seed rule), so the search and random sampling of the same N
see the same seeds.

The objective f = value (min) or -value (max) of the metric; a run with no value (an error) is
given the worst f seen so far plus one, so the search moves away from it. Deterministic for a
seed: CMA-ES draws from numpy's global random state, which is swapped in and out around every
call, so ``--resume`` replays the search and finds the same candidates on disk.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpcism_mj.campaign.plan import Base, PlannedRun, Spec, planned_run, resolve, seeds
from mpcism_mj.errors import ConfigError

SIGMA0 = 0.3  # initial CMA-ES step, in box widths
STALL_GENERATIONS = 10  # restart when the worst case found has not improved for this many


@dataclass(frozen=True)
class Objective:
    """``min:<metric>`` or ``max:<metric>``: the direction that is the worse case."""

    metric: str
    largest: bool

    @classmethod
    def parse(cls, text: str) -> Objective:
        sense, sep, metric = text.partition(":")
        if not sep or sense not in ("min", "max") or not metric.strip():
            raise ConfigError(f"--search {text}: expected min:<metric> or max:<metric>")
        return cls(metric.strip(), sense == "max")

    def f(self, row: dict[str, Any]) -> float | None:
        value = row.get(self.metric)
        if not isinstance(value, int | float) or isinstance(value, bool):
            return None
        if not math.isfinite(value):
            return None
        return -float(value) if self.largest else float(value)


class _Isolated:
    """numpy's global random state for CMA-ES alone (``cma`` samples from the legacy global
    state, hence the legacy calls here)."""

    def __init__(self, seed: int) -> None:
        outer = np.random.get_state()  # noqa: NPY002
        np.random.seed(seed)  # noqa: NPY002
        self.state = np.random.get_state()  # noqa: NPY002
        np.random.set_state(outer)  # noqa: NPY002

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        outer = np.random.get_state()  # noqa: NPY002
        np.random.set_state(self.state)  # noqa: NPY002
        try:
            yield
        finally:
            self.state = np.random.get_state()  # noqa: NPY002
            np.random.set_state(outer)  # noqa: NPY002


def search(
    spec: Spec,
    base: Base,
    evaluate: Callable[[list[PlannedRun]], dict[int, dict[str, Any]]],
) -> tuple[list[PlannedRun], list[dict[str, Any]]]:
    """Spend ``spec.runs`` runs; ``evaluate(batch)`` returns the rows of a batch by index.

    Returns the runs in index order and the per-generation log.
    """
    import cma

    objective = Objective.parse(spec.search or "")
    dims = len(spec.dists)
    pad = 1 if dims == 1 else 0
    run_seeds = [s for s, _ in seeds(spec)]
    restart_rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 1]))
    cma_seed = int(np.random.SeedSequence([spec.seed, 2]).generate_state(1)[0]) % (2**31 - 2) + 1
    random_state = _Isolated(cma_seed)
    runs: list[PlannedRun] = []
    log: list[dict[str, Any]] = []
    best = math.inf
    worst_f = 0.0
    popsize, x0 = None, [0.5] * (dims + pad)
    stalled = 0  # generations since the worst case found last improved
    while len(runs) < spec.runs:
        options = {"bounds": [0.0, 1.0], "seed": cma_seed + len(log), "verbose": -9}
        if popsize:
            options["popsize"] = popsize
        with random_state.active():
            es = cma.CMAEvolutionStrategy(x0, SIGMA0, options)
        while len(runs) < spec.runs:
            with random_state.active():
                candidates = [np.clip(np.asarray(z, dtype=float), 0, 1) for z in es.ask()]
            take = min(len(candidates), spec.runs - len(runs))
            batch = []
            for z in candidates[:take]:
                index = len(runs) + len(batch)
                values = {d.key.text: d.from_unit(z[j]) for j, d in enumerate(spec.dists)}
                candidate = planned_run(spec, base, index, run_seeds[index], values)
                with contextlib.suppress(ConfigError):  # else its worker reports it in its row
                    candidate = resolve(base, candidate)[0]  # with its config hash
                batch.append(candidate)
            rows = evaluate(batch)
            fs = []
            before = best
            for run in batch:
                f = objective.f(rows[run.index])
                if f is not None:
                    worst_f = max(worst_f, f)
                    best = min(best, f)
                fs.append(f)
            stalled = 0 if best < before else stalled + 1
            fs = [worst_f + 1.0 if f is None else f for f in fs]
            if take == len(candidates):
                with random_state.active():
                    es.tell(candidates, fs)
            runs += batch
            log.append(
                {
                    "generation": len(log),
                    "first_run": batch[0].index,
                    "last_run": batch[-1].index,
                    "popsize": len(candidates),
                    "sigma": float(es.sigma),
                    "best": (-best if objective.largest else best) if math.isfinite(best) else None,
                }
            )
            if es.stop() or stalled >= STALL_GENERATIONS:
                break
        stalled = 0
        popsize = 2 * es.popsize
        x0 = list(restart_rng.uniform(0, 1, dims + pad))
    return runs, log


__all__ = ["Objective", "search"]
