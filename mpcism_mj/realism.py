"""What sensing and actuation as on hardware do to each ISM variant and to the MPC.

``python -m mpcism_mj.realism [--out DIR] [--workers 2] [--quick] [--plants cart,arm]`` runs
every variant below under every setting below (one non-ideality at a time, at a few levels,
the rest of the file as shipped: same seed, disturbance, x0), prints the tables and writes
``realism.md`` (the tables), ``realism.json`` (every run's numbers and overrides) and
``realism.png`` into DIR (default ``runs/realism-<timestamp>``). ``docs/realism.md`` holds
one run of it.

Variants. The cart (``cart_ism_mpc``, Sec. 7): the continuous ISM with the sign law (13), a
boundary layer and the filtered sign, the MPC without ISM, and ``cart_multirate``'s discrete
ISM (24)-(26) with d_hat = d_{t-1}. The arm (``arm_tracking``, docs/manipulator.md) the same,
with ``arm_multirate`` for the discrete ISM and, without ISM, no tightening (its open-loop
bound leaves no box, as in ``mpcism-mj compare``).

Settings (``[sensing]``, ``[actuation]``; levels in SI units, delays the same in seconds on
both plants): white Gaussian noise on every state (standard deviation), encoder quantization
of the positions (velocity measured exactly), an encoder (quantized positions and the
velocity from their backward difference, raw or through a 5 ms low-pass), a sensing delay, an
actuation delay, and a first-order actuator lag.

Columns. Accuracy: x_RMS on the cart (Sec. 7), the RMS of the joint-position tracking error
norm on the arm [mrad]; |x - x_nom|max, the largest deviation from the nominal the ISM
enforces; chattering, the total variation per second of the applied input (the actuator's
output: the lag smooths it) [N/s, N m/s]; the peak applied input; the steps with a true
state bound violated; residual alarms, the MPC periods whose measured one-period residual
exceeded the design's gamma and (discrete ISM) the ISM steps whose residual exceeded its
bound. Every metric is on the true state; the controller sees the measured one.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

DURATION = {"cart": 4.0, "arm": 3.0}  # [s] simulated per run
QUICK_DURATION = 0.2  # [s] --quick: a smoke run of the same sweep's structure


@dataclass(frozen=True)
class Variant:
    """A controller stack: a shipped file and the overrides that make the variant."""

    plant: str  # "cart" or "arm"
    label: str
    file: str
    overrides: tuple[str, ...] = ()


@dataclass(frozen=True)
class Setting:
    """One non-ideality at one level (``kind`` 'ideal' for none)."""

    kind: str
    label: str
    level: float  # in the kind's unit (below), 0 for ideal
    overrides: tuple[str, ...] = ()


VARIANTS = (
    Variant("cart", "sign ISM", "cart_ism_mpc", ("ism.variant='sign'",)),
    Variant("cart", "boundary ISM", "cart_ism_mpc", ("ism.variant='boundary'",)),
    Variant("cart", "filtered ISM", "cart_ism_mpc", ("ism.variant='filtered'",)),
    Variant("cart", "discrete ISM (d_hat)", "cart_multirate"),
    Variant("cart", "MPC, no ISM", "cart_ism_mpc", ("ism.enabled=false",)),
    Variant("arm", "sign ISM", "arm_tracking", ("ism.variant='sign'",)),
    Variant("arm", "boundary ISM", "arm_tracking", ("ism.variant='boundary'",)),
    Variant("arm", "filtered ISM", "arm_tracking", ("ism.variant='filtered'",)),
    Variant("arm", "discrete ISM (d_hat)", "arm_multirate"),
    Variant("arm", "MPC, no ISM", "arm_tracking", ("ism.enabled=false", "mpc.tighten=false")),
)


def settings(plant: str, dt: float) -> tuple[Setting, ...]:
    """The sweep for one plant: physics step ``dt`` [s] turns delays into steps."""
    cart = plant == "cart"
    noise = (1e-3, 1e-2) if cart else (1e-4, 1e-3)  # [m, m/s] or [rad, rad/s]
    res = (1e-4, 1e-3)  # [m] or [rad]
    unit = "m" if cart else "rad"

    def steps(seconds: float) -> int:
        return round(seconds / dt)

    out = [Setting("ideal", "ideal", 0.0)]
    out += [Setting("noise", f"noise σ = {s:g} {unit}", s, (f"sensing.noise={s}",)) for s in noise]
    out += [
        Setting("quantization", f"quantization {r:g} {unit}", r, (f"sensing.quantization={r}",))
        for r in res
    ]
    encoder = (f"sensing.quantization={res[0]}",)
    out += [
        Setting(
            "encoder",
            f"encoder {res[0]:g} {unit}, difference velocity",
            res[0],
            (*encoder, "sensing.velocity='difference'"),
        ),
        Setting(
            "encoder",
            f"encoder {res[0]:g} {unit}, 5 ms filtered velocity",
            res[0],
            (*encoder, "sensing.velocity='filtered'", "sensing.velocity_tau=0.005"),
        ),
    ]
    out += [
        Setting("delay", f"sensing delay {s * 1e3:g} ms", s, (f"sensing.delay={steps(s)}",))
        for s in (0.001, 0.005)
    ]
    out += [
        Setting(
            "actuation delay", "actuation delay 5 ms", 0.005, (f"actuation.delay={steps(0.005)}",)
        )
    ]
    out += [
        Setting("lag", f"actuator lag {s * 1e3:g} ms", s, (f"actuation.lag={s}",))
        for s in (0.002, 0.01)
    ]
    return tuple(out)


PHYSICS_DT = {"cart": 0.0005, "arm": 0.001}  # [s] the MJCF files' timesteps (checked in run)


def _one(job: tuple[Variant, Setting, float]) -> dict[str, Any]:
    """One run (a pure worker): the row of the tables."""
    from mpcism_mj import api

    variant, setting, duration = job
    overrides = [
        *variant.overrides,
        *setting.overrides,
        f"sim.duration={duration}",
        "sim.progress=false",
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the run's own warnings: its numbers say more
        stack, _, m = api.run(variant.file, overrides)
    if abs(stack.schedule.dt - PHYSICS_DT[variant.plant]) > 1e-12:
        raise RuntimeError(f"{variant.file}: physics step {stack.schedule.dt} is not the sweep's")
    arm = variant.plant == "arm"
    if arm:
        accuracy = float(np.sqrt(np.sum(np.square(m["tracking_rms_joints"])))) * 1e3  # [mrad]
        peak = [float(v) for v in m["peak_torque"]]
    else:
        accuracy = m["x_rms"]
        peak = [m["max_abs_u"]]
    return {
        "plant": variant.plant,
        "variant": variant.label,
        "file": variant.file,
        "setting": setting.label,
        "duration": duration,
        "kind": setting.kind,
        "level": setting.level,
        "overrides": overrides,
        "status": m["status"],
        "accuracy": accuracy,
        "max_dev_nominal": m.get("max_dev_nominal", float("nan")),
        "u_tv_per_s": m["u_tv_per_s"],
        "u_cmd_tv_per_s": m.get("u_cmd_tv_per_s", m["u_tv_per_s"]),
        "peak_u": peak,
        "state_violation_steps": m["state_violation_steps"],
        "max_state_violation": m["max_state_violation"],
        "mpc_residual_periods_above": m.get("mpc_residual_periods_above", 0),
        "mpc_residual_periods": m.get("mpc_residual_periods", 0),
        "residual_steps_above": m.get("residual_steps_above"),
        "mpc_fallbacks": m.get("mpc_fallbacks", 0),
        "within_assumption": m["within_assumption"],
        "measurement_error_max": m.get("measurement_error_max"),
    }


def sweep(
    plants: tuple[str, ...], duration: dict[str, float], workers: int, quick: bool = False
) -> list[dict[str, Any]]:
    """Every (variant, setting) of ``plants``, in table order; ``quick``: the ideal setting
    and the first level of each kind only."""
    jobs = []
    for plant in plants:
        chosen = settings(plant, PHYSICS_DT[plant])
        if quick:  # the first setting of each kind
            chosen = tuple({s.kind: s for s in reversed(chosen)}.values())[::-1]
        for s in chosen:
            for v in VARIANTS:
                if v.plant == plant:
                    jobs.append((v, s, duration[plant]))
    if workers <= 1:
        return [_one(job) for job in jobs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_one, jobs))


# --- tables ----------------------------------------------------------------------------------

ACCURACY = {"cart": "x_RMS", "arm": "tracking RMS [mrad]"}
INPUT_UNIT = {"cart": "N", "arm": "N m"}


def _cell(row: dict[str, Any], what: str) -> str:
    if what == "accuracy":
        return f"{row['accuracy']:.4f}" if row["plant"] == "cart" else f"{row['accuracy']:.3g}"
    if what == "dev":
        return f"{row['max_dev_nominal']:.3g}"
    if what == "chattering":
        tv, cmd = row["u_tv_per_s"], row["u_cmd_tv_per_s"]
        return f"{tv:.3g}" if abs(cmd - tv) <= 1e-9 * max(tv, 1.0) else f"{tv:.3g} ({cmd:.3g})"
    if what == "peak":
        return " / ".join(f"{v:.3g}" for v in row["peak_u"])
    if what == "alarms":
        ism = row["residual_steps_above"]
        text = f"{row['state_violation_steps']} / {row['mpc_residual_periods_above']}"
        return text + (f" / {ism}" if ism is not None else "")
    raise ValueError(what)


TABLES = (
    ("accuracy", "Accuracy: {accuracy}"),
    ("dev", "Largest deviation from the nominal the ISM enforces, max |x - x_nom| [state norm]"),
    (
        "chattering",
        "Chattering: total variation of the applied input per second [{unit}/s] "
        "(the command's in brackets where the actuator made them differ)",
    ),
    ("peak", "Peak applied input [{unit}]{joints}"),
    (
        "alarms",
        "Steps with a state bound violated / MPC periods whose residual exceeded gamma "
        "(of {periods}) / discrete ISM steps whose residual exceeded its bound",
    ),
)


def tables(rows: list[dict[str, Any]]) -> str:
    """The markdown tables: per plant, one per quantity, settings down, variants across."""
    out = []
    for plant in dict.fromkeys(r["plant"] for r in rows):
        mine = [r for r in rows if r["plant"] == plant]
        variants = list(dict.fromkeys(r["variant"] for r in mine))
        names = list(dict.fromkeys(r["setting"] for r in mine))
        cell = {(r["setting"], r["variant"]): r for r in mine}
        files = ", ".join(dict.fromkeys(f"`{r['file']}`" for r in mine))
        out.append(f"### {plant} ({files}, {mine[0]['duration']:g} s)\n")
        periods = mine[0]["mpc_residual_periods"]
        for what, title in TABLES:
            joints = " (shoulder / elbow)" if plant == "arm" else ""
            heading = title.format(
                accuracy=ACCURACY[plant], unit=INPUT_UNIT[plant], joints=joints, periods=periods
            )
            out.append(f"{heading}:\n")
            out.append("| setting | " + " | ".join(variants) + " |")
            out.append("| --- |" + " ---: |" * len(variants))
            for name in names:
                values = [_cell(cell[(name, v)], what) for v in variants]
                out.append(f"| {name} | " + " | ".join(values) + " |")
            out.append("")
    return "\n".join(out)


# --- figure ----------------------------------------------------------------------------------

# (key, axis label) per plant: the cart's x_RMS is its MPC's transient, the same for every
# variant within 0.2 %: its ISM's work shows in the deviation from the nominal instead.
FIGURE_QUANTITIES = {
    "cart": (
        ("max_dev_nominal", "max |x - x_nom| [state norm]"),
        ("u_tv_per_s", "chattering [N/s]"),
    ),
    "arm": (("accuracy", "tracking RMS [mrad]"), ("u_tv_per_s", "chattering [N m/s]")),
}
FIGURE_KINDS = (
    ("noise", "noise σ"),
    ("quantization", "quantization res"),
    ("delay", "sensing delay"),
    ("lag", "actuator lag τ"),
)


def figure(rows: list[dict[str, Any]], path: Path) -> Path:
    """Accuracy (cart: the deviation from the nominal) and chattering against the level of
    each non-ideality, per plant, one line per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plants = list(dict.fromkeys(r["plant"] for r in rows))
    fig, axes = plt.subplots(
        2 * len(plants), len(FIGURE_KINDS), figsize=(15, 3.1 * 2 * len(plants)), squeeze=False
    )
    handles = {}
    for p, plant in enumerate(plants):
        mine = [r for r in rows if r["plant"] == plant]
        ideal = {r["variant"]: r for r in mine if r["kind"] == "ideal"}
        unit = "m" if plant == "cart" else "rad"
        for q, (key, label) in enumerate(FIGURE_QUANTITIES[plant]):
            for k, (kind, title) in enumerate(FIGURE_KINDS):
                ax = axes[2 * p + q, k]
                levels = sorted({r["level"] for r in mine if r["kind"] == kind})
                ticks = ["ideal", *(_level_text(kind, v, unit) for v in levels)]
                for variant, first in ideal.items():
                    series = [first[key]] + [
                        next(
                            r[key]
                            for r in mine
                            if r["kind"] == kind and r["level"] == v and r["variant"] == variant
                        )
                        for v in levels
                    ]
                    (line,) = ax.plot(range(len(ticks)), series, marker="o", label=variant)
                    handles.setdefault(variant, line)
                ax.set_xticks(range(len(ticks)), ticks)
                ax.set_yscale("log")
                ax.grid(True, which="both", alpha=0.3)
                units = {"noise": f"{unit}, {unit}/s", "quantization": unit}.get(kind, "ms")
                ax.set_xlabel(f"{plant}: {title} [{units}]")
                if k == 0:
                    ax.set_ylabel(f"{plant}: {label}")
    fig.legend(
        list(handles.values()), list(handles), loc="lower center", ncol=len(handles), frameon=False
    )
    fig.suptitle(
        "Sensing and actuation as on hardware: what each non-ideality does to each ISM variant "
        "and to the MPC alone (seed 0; python -m mpcism_mj.realism)"
    )
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _level_text(kind: str, value: float, unit: str) -> str:
    if kind in ("delay", "lag"):
        return f"{value * 1e3:g}"
    return f"{value:g}"


# --- command line ----------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mpcism_mj.realism", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--out", type=Path, help="folder (default runs/realism-<timestamp>)")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--plants", default="cart,arm", help="cart, arm or both (default)")
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"{QUICK_DURATION:g} s runs, the first level of each kind only (a smoke run)",
    )
    args = parser.parse_args(argv)
    plants = tuple(p.strip() for p in args.plants.split(",") if p.strip())
    bad = [p for p in plants if p not in DURATION]
    if bad or not plants:
        parser.error(f"--plants must name 'cart' and/or 'arm', got '{args.plants}'")
    out = args.out or Path("runs") / f"realism-{datetime.now():%Y%m%d-%H%M%S}"
    duration = {p: QUICK_DURATION if args.quick else DURATION[p] for p in plants}
    rows = sweep(plants, duration, args.workers, quick=args.quick)
    out.mkdir(parents=True, exist_ok=True)
    text = tables(rows)
    command = "python -m mpcism_mj.realism " + " ".join(argv if argv is not None else sys.argv[1:])
    (out / "realism.md").write_text(f"`{command.strip()}`\n\n{text}\n")
    (out / "realism.json").write_text(json.dumps(rows, indent=1, default=_json))
    figure(rows, out / "realism.png")
    print(text)
    print(f"wrote {out / 'realism.md'}, {out / 'realism.json'}, {out / 'realism.png'}")
    return 0


def _json(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(type(value))


if __name__ == "__main__":
    sys.exit(main())
