"""A campaign's plan: every run's (index, seed, overrides), decided before anything runs.

Seed rule (``docs/campaigns.md``): ``children = numpy.random.SeedSequence(S).spawn(N)``;
run i has ``sim.seed = int(children[i].generate_state(1)[0])`` and its varied values are
drawn from ``numpy.random.default_rng(children[i])``, one draw per ``--vary`` argument in
the order of the command line. So run i's values depend on (S, i, the --vary list) only: a
campaign of 2N runs starts with the N runs of the campaign of N.

``--grid KEY=V1,V2,...``: the full factorial of the grid values (first grid argument
slowest) crossed with the N runs; run index = g N + i for grid point g. ``--design lhs`` /
``sobol``: the --vary values of the N runs from one space-filling design (``designs``),
sim.seed by the seed rule still. **Decision:** the N
seeds and drawn values are the same at every grid point (common random numbers), so the
difference between two grid points is the grid value's, not the sample's.

Keys (``arguments.Key``): any dotted config key, with ``[i]`` element indices for list keys
(``sim.x0[0]``, ``mpc.Q[1][1]``): the element is replaced in the resolved config's list (the
file's value with the ``--set`` overrides applied) and the whole list is set.

Size: at most ``MAX_RUNS`` runs (``--runs`` times the grid points), and no more than the
memory available holds at ``BYTES_PER_RUN``: the plan is made, and every run's configuration
loaded and checked, before the first run starts (about 2 ms a run), so a plan too large is
refused before anything is made.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import os
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpcism_mj import config as config_mod
from mpcism_mj.campaign import designs, stop
from mpcism_mj.campaign.arguments import Dist, GridAxis, Key, toml_value
from mpcism_mj.errors import ConfigError
from mpcism_mj.resources import controller_path, model_path, shipped_names
from mpcism_mj.running import provenance

SEED_KEY = "sim.seed"
MAX_RUNS = 100_000  # runs of one campaign, --runs times the grid points
# memory one planned run takes while the campaign runs: its plan entry, its JSON for
# campaign.json, its row in the table (measured about 2 kB on the cart; 4x that)
BYTES_PER_RUN = 8_000


def available_memory() -> int | None:
    """Bytes of memory this machine can still give (Linux ``MemAvailable``), or None."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_size(runs: int, points: int) -> None:
    """Refuse a plan beyond ``MAX_RUNS`` or beyond the memory available (``ConfigError``)."""
    total = runs * points
    what = f"--runs {runs}" + (f" x {points} grid points = {total} runs" if points > 1 else "")
    if total > MAX_RUNS:
        raise ConfigError(
            f"{what}: a campaign has at most {MAX_RUNS} runs (every run is planned and checked "
            f"before the first starts); split it into campaigns with different --seed"
        )
    memory = available_memory()
    if memory is not None and total * BYTES_PER_RUN > memory:
        raise ConfigError(
            f"{what}: the plan needs about {total * BYTES_PER_RUN / 1e9:.2g} GB at "
            f"{BYTES_PER_RUN} bytes a run, more than the {memory / 1e9:.2g} GB of memory "
            f"available; plan fewer runs"
        )


@dataclass(frozen=True)
class Spec:
    """What the command asks for; two commands with equal specs make the same plan."""

    config: str  # a shipped name, or an absolute path to a TOML file
    runs: int
    seed: int = 0
    vary: tuple[str, ...] = ()
    grid: tuple[str, ...] = ()
    sets: tuple[str, ...] = ()
    search: str | None = None
    design: str | None = None  # "lhs" | "sobol": the --vary keys from one design (designs)
    dists: tuple[Dist, ...] = field(default=(), compare=False, repr=False)
    axes: tuple[GridAxis, ...] = field(default=(), compare=False, repr=False)

    @classmethod
    def make(
        cls,
        config: str,
        runs: int,
        seed: int = 0,
        vary: list[str] | tuple[str, ...] = (),
        grid: list[str] | tuple[str, ...] = (),
        sets: list[str] | tuple[str, ...] = (),
        search: str | None = None,
        design: str | None = None,
    ) -> Spec:
        """Parse and cross-check the arguments (one-line ``ConfigError`` naming the argument)."""
        if runs < 1:
            raise ConfigError(f"--runs must be >= 1, got {runs}")
        if seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {seed}")
        check_size(runs, 1)
        dists = tuple(Dist.parse(v) for v in vary)
        axes = tuple(GridAxis.parse(g) for g in grid)
        check_size(runs, math.prod(len(a.values) for a in axes))
        set_keys = []
        for text in sets:
            parts, _ = config_mod.parse_override(text)
            set_keys.append((f"--set {text}", Key(".".join(parts), ".".join(parts))))
        varied = [(d.arg, d.key) for d in dists] + [(a.arg, a.key) for a in axes]
        for arg, key in varied + set_keys:
            if key.dotted == SEED_KEY:
                raise ConfigError(f"{arg}: sim.seed is set per run from --seed (the seed rule)")
        for (arg1, k1), (arg2, k2) in itertools.combinations(varied, 2):
            if k1.overlaps(k2):
                raise ConfigError(f"{arg2}: {k2.text} is already varied by {arg1}")
        for arg, key in varied:
            for set_arg, set_key in set_keys:
                if set_key.dotted == key.dotted and not key.indices:
                    raise ConfigError(f"{arg}: {key.text} is also fixed by {set_arg}")
        if search is not None:
            if not dists:
                raise ConfigError("--search needs --vary ranges to search in")
            if axes:
                raise ConfigError("--search cannot be combined with --grid")
        if design is not None:
            designs.check(design, dists, runs, search)
        return cls(
            config=config_name(config),
            runs=runs,
            seed=seed,
            vary=tuple(vary),
            grid=tuple(grid),
            sets=tuple(sets),
            search=search,
            design=design,
            dists=dists,
            axes=axes,
        )

    @property
    def varied_keys(self) -> list[str]:
        """The table's varied columns: grid keys, then --vary keys, in command order."""
        return [a.key.text for a in self.axes] + [d.key.text for d in self.dists]

    @property
    def grid_points(self) -> list[tuple[Any, ...]]:
        """The grid's points, first grid argument slowest (one empty point without --grid)."""
        return list(itertools.product(*(a.values for a in self.axes)))

    @property
    def total(self) -> int:
        """Runs in all: ``--runs`` times the grid points."""
        return self.runs * math.prod(len(a.values) for a in self.axes)

    def to_dict(self) -> dict[str, Any]:
        """The arguments as ``campaign.json`` stores them (``--resume`` compares them)."""
        return {
            "config": self.config,
            "runs": self.runs,
            "seed": self.seed,
            "vary": list(self.vary),
            "grid": list(self.grid),
            "set": list(self.sets),
            "search": self.search,
            "design": self.design,
        }


def config_name(text: str) -> str:
    """A shipped controller name as is, any other file as an absolute path (workers and the
    reproduce commands may run in another folder)."""
    path = controller_path(text)
    if text in shipped_names("controllers", ".toml") and path.stem == text:
        return text
    return str(path)


@dataclass(frozen=True)
class PlannedRun:
    """One run of the plan: ``overrides`` (``--set`` texts, ``sim.seed`` not included), the
    value of each varied key and, once its configuration is loaded (``resolve``), the
    ``config_hash`` of that configuration and the ``model_sha256`` of its MJCF file."""

    index: int
    seed: int
    values: dict[str, Any]
    overrides: tuple[str, ...]
    config_hash: str | None = None
    model_sha256: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The plan entry as ``campaign.json`` stores it."""
        out = {"run": self.index, "seed": self.seed, "values": self.values}
        out["overrides"] = list(self.overrides)
        if self.config_hash is not None:
            out["config_hash"] = self.config_hash
            out["model_sha256"] = self.model_sha256
        return out

    def all_overrides(self) -> list[str]:
        """``sim.seed=<seed>`` and the run's overrides: its ``--set`` texts."""
        return [f"{SEED_KEY}={self.seed}", *self.overrides]


def seeds(spec: Spec) -> list[tuple[int, np.random.Generator]]:
    """(sim.seed, generator of the varied values) of runs 0..N-1 (the seed rule)."""
    children = np.random.SeedSequence(spec.seed).spawn(spec.runs)
    return [(int(c.generate_state(1)[0]), np.random.default_rng(c)) for c in children]


class Base:
    """The resolved configuration (file + ``--set``) that element overrides start from."""

    def __init__(self, spec: Spec) -> None:
        self.path = controller_path(spec.config)
        self.raw = config_mod.read_toml(self.path)
        self.sets = list(spec.sets)
        self.resolved = self.load(self.sets).to_dict()

    def load(self, overrides: list[str]) -> config_mod.Config:
        """``config.load(name, overrides)`` without re-reading the file."""
        raw = config_mod.apply_overrides(self.raw, overrides)
        return config_mod.from_dict(raw, name=self.path.stem, source=self.path)

    def overrides(self, assignments: list[tuple[Key, Any]], arg_of: dict[str, str]) -> list[str]:
        """``--set`` texts for (key, value) pairs; elements of one list key become one text."""
        whole: dict[str, Any] = {}
        for key, value in assignments:
            if not key.indices:
                whole[key.dotted] = value
                continue
            if key.dotted not in whole:
                whole[key.dotted] = copy.deepcopy(self.lookup(key, arg_of[key.text]))
            _set_element(whole[key.dotted], key, value, arg_of[key.text])
        return [f"{k}={toml_value(v)}" for k, v in whole.items()]

    def lookup(self, key: Key, arg: str) -> Any:
        """The resolved list that ``key`` indexes (``ConfigError`` naming ``arg`` if none)."""
        table: Any = self.resolved
        for part in key.dotted.split("."):
            if not isinstance(table, dict) or part not in table:
                valid = sorted(table) if isinstance(table, dict) else []
                raise ConfigError(f"{arg}: unknown key '{key.dotted}'. Valid keys here: {valid}")
            table = table[part]
        if not isinstance(table, list):
            raise ConfigError(f"{arg}: {key.dotted} is not a list (its value is {table!r})")
        return table


def _set_element(target: list, key: Key, value: Any, arg: str) -> None:
    for depth, j in enumerate(key.indices):
        if not isinstance(target, list) or j >= len(target):
            size = len(target) if isinstance(target, list) else 0
            where = key.dotted + "".join(f"[{i}]" for i in key.indices[:depth])
            raise ConfigError(f"{arg}: {where} has {size} entries, index {j} is out of range")
        if depth == len(key.indices) - 1:
            target[j] = value
        else:
            target = target[j]


def make_plan(spec: Spec, base: Base) -> list[PlannedRun]:
    """Every run of a sampling campaign, in index order (seed rule in the module docstring)."""
    arg_of = {d.key.text: d.arg for d in spec.dists} | {a.key.text: a.arg for a in spec.axes}
    if spec.design is None:
        draws = [(seed, [d.draw(rng) for d in spec.dists]) for seed, rng in seeds(spec)]
    else:  # sim.seed by the seed rule, the values from the design (``designs``)
        points = designs.values(spec.design, spec.dists, spec.seed, spec.runs)
        draws = [(seed, point) for (seed, _), point in zip(seeds(spec), points, strict=True)]
    plan = []
    for g, point in enumerate(spec.grid_points):
        for i, (seed, drawn) in enumerate(draws):
            stop.check()  # a stop signal whose exception Python ignored
            pairs = [*zip([a.key for a in spec.axes], point, strict=True)]
            pairs += zip([d.key for d in spec.dists], drawn, strict=True)
            values = {key.text: value for key, value in pairs}
            overrides = tuple([*spec.sets, *base.overrides(pairs, arg_of)])
            plan.append(PlannedRun(g * spec.runs + i, seed, values, overrides))
    return plan


def planned_run(
    spec: Spec, base: Base, index: int, seed: int, values: dict[str, Any]
) -> PlannedRun:
    """The run of given varied values (a search candidate)."""
    arg_of = {d.key.text: d.arg for d in spec.dists}
    pairs = [(d.key, values[d.key.text]) for d in spec.dists]
    return PlannedRun(
        index, seed, dict(values), tuple([*spec.sets, *base.overrides(pairs, arg_of)])
    )


def check_arguments(spec: Spec, base: Base) -> None:
    """Each --vary / --grid argument on its own, so an error names the argument."""
    checks = [(d.arg, d.key, v) for d in spec.dists for v in d.samples()]
    checks += [(a.arg, a.key, v) for a in spec.axes for v in a.values]
    for arg, key, value in checks:
        try:
            base.load([*base.sets, *base.overrides([(key, value)], {key.text: arg})])
        except ConfigError as exc:
            message = str(exc)
            raise ConfigError(message if message.startswith(arg) else f"{arg}: {message}") from None


def run_label(run: PlannedRun) -> str:
    """'run 3 (mpc.N=12, sim.seed=4)', or 'run 3' for a run that varies nothing."""
    values = ", ".join(f"{k}={toml_value(v)}" for k, v in run.values.items())
    return f"run {run.index} ({values})" if values else f"run {run.index}"


def resolve(base: Base, run: PlannedRun) -> tuple[PlannedRun, config_mod.Config]:
    """Load ``run``'s configuration as ``mpcism-mj run`` would (``ConfigError`` naming the run
    and its values); return the run with its ``config_hash`` and ``model_sha256``, and the
    configuration."""
    try:
        cfg = base.load(run.all_overrides())
        model = model_path(cfg.plant.model, relative_to=cfg.source.parent if cfg.source else None)
    except ConfigError as exc:
        raise ConfigError(f"{run_label(run)}: {exc}") from None
    hashed = dataclasses.replace(
        run,
        config_hash=provenance.config_hash(cfg.to_dict()),
        model_sha256=provenance.file_hash(Path(model)),
    )
    return hashed, cfg


def reproduce_command(config: str, run: PlannedRun) -> str:
    """The ``mpcism-mj run`` command line that repeats ``run`` exactly."""
    sets = " ".join(f"--set {shlex.quote(o)}" for o in run.all_overrides())
    return f"mpcism-mj run {shlex.quote(config)} {sets}"


def canonical_command(spec: Spec) -> str:
    """The command that makes this plan (backend and output options left out)."""
    words = ["mpcism-mj", "campaign", spec.config, "--runs", str(spec.runs)]
    words += ["--seed", str(spec.seed)]
    for flag, items in (("--set", spec.sets), ("--grid", spec.grid), ("--vary", spec.vary)):
        for item in items:
            words += [flag, item]
    if spec.search:
        words += ["--search", spec.search]
    if spec.design:
        words += ["--design", spec.design]
    return shlex.join(words)


__all__ = [
    "BYTES_PER_RUN",
    "MAX_RUNS",
    "Base",
    "PlannedRun",
    "Spec",
    "available_memory",
    "canonical_command",
    "check_arguments",
    "check_size",
    "make_plan",
    "planned_run",
    "reproduce_command",
    "resolve",
    "seeds",
]
