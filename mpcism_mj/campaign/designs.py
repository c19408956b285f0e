"""``--design lhs`` / ``--design sobol``: the ``--vary`` keys drawn together from a
space-filling design instead of one by one (``docs/campaigns.md``, "The plan and the seed
rule").

Every ``--vary`` must then be ``uniform(a,b)``: the design's N points z in [0, 1)^d (d the
number of ``--vary`` keys, in command-line order) are mapped to a + z (b - a) per key.

- ``lhs``: ``scipy.stats.qmc.LatinHypercube(d)``: each key's N values fall one in each of
  its N equal strata of [a, b).
- ``sobol``: ``scipy.stats.qmc.Sobol(d, scramble=True)``, ``random_base2(m)`` for
  N = 2^m. **Decision:** an N that is not a power of 2 is refused (one line, exit 2), not
  warned about: Sobol' points are balanced only at powers of 2, and a campaign that
  silently loses the balance it asked for would be worse than one that does not start.

Both are seeded from the campaign's ``--seed`` S alone, by
``numpy.random.default_rng(numpy.random.SeedSequence([S, 3]))`` (the search uses [S, 1]
and [S, 2]), so the plan is the same for the same command and ``--resume`` finds the same
runs. ``sim.seed`` keeps the seed rule (run i: ``children[i]``). Unlike sampling, a design
of 2N points does not start with the design of N.
"""

from __future__ import annotations

import numpy as np

from mpcism_mj.campaign.arguments import Dist
from mpcism_mj.errors import ConfigError

DESIGNS = ("lhs", "sobol")
STREAM = 3  # SeedSequence([S, STREAM]): the design's own stream of the campaign seed


def check(design: str, dists: tuple[Dist, ...], runs: int, search: str | None) -> None:
    """Refuse a design that cannot be made (``ConfigError``, one line naming why)."""
    arg = f"--design {design}"
    if design not in DESIGNS:
        raise ConfigError(f"{arg}: expected one of {', '.join(DESIGNS)}")
    if search is not None:
        raise ConfigError(f"{arg}: a design is a plan made before the runs; --search makes its own")
    if not dists:
        raise ConfigError(f"{arg}: needs --vary KEY=uniform(a,b) keys to spread the runs over")
    for d in dists:
        if d.kind != "uniform":
            raise ConfigError(
                f"{arg}: {d.arg} is {d.kind}; a design spreads uniform(a,b) keys only"
            )
    if design == "sobol" and runs & (runs - 1):
        below = 1 << (runs.bit_length() - 1)
        raise ConfigError(
            f"{arg}: --runs {runs} is not a power of 2 (Sobol' points are balanced only at "
            f"powers of 2); use --runs {below} or {2 * below}, or --design lhs"
        )


def unit_points(design: str, seed: int, runs: int, dims: int) -> np.ndarray:
    """(runs, dims) points of ``design`` in [0, 1), seeded from the campaign ``seed``."""
    from scipy.stats import qmc

    rng = np.random.default_rng(np.random.SeedSequence([seed, STREAM]))
    if design == "lhs":
        return qmc.LatinHypercube(d=dims, rng=rng).random(runs)
    return qmc.Sobol(d=dims, scramble=True, rng=rng).random_base2(runs.bit_length() - 1)


def values(design: str, dists: tuple[Dist, ...], seed: int, runs: int) -> list[list[float]]:
    """Per run, the value of each ``--vary`` key (command-line order): a + z (b - a)."""
    z = unit_points(design, seed, runs, len(dists))
    lo = np.array([d.params[0] for d in dists])
    hi = np.array([d.params[1] for d in dists])
    return [[float(v) for v in lo + row * (hi - lo)] for row in z]


__all__ = ["DESIGNS", "check", "unit_points", "values"]
