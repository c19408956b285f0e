"""The registries as a plain container, and a scheme that brings a settings section of its own.

A scheme registered from a script declares its sections where it registers
(``@SCHEMES.add(name, sections={...})``); the configuration then parses them with the same
strict one-line errors as the shipped ones, refuses them for another scheme, and drops them
when the file runs under another scheme. The shipped registrations are found through the
``mpcism_mj.plugins`` entry points (or ``mpcism_mj.shipped`` by name).
"""

from __future__ import annotations

import ast
import dataclasses
import re
import subprocess
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

import mpcism_mj
from mpcism_mj import config as config_mod
from mpcism_mj import registry
from mpcism_mj.config import MPCConfig, TubeConfig
from mpcism_mj.registry import SCHEMES

ROOT = Path(__file__).resolve().parent.parent
SHORT = {"plant": {"model": "cart_spring_damper"}, "sim": {"duration": 0.4}}


@dataclass(frozen=True)
class MyGainConfig:
    """[my_gain]: u = -(kp q + kd v) [N], clipped to the input box."""

    kp: float = 1.0
    kd: float = 0.5

    def __post_init__(self) -> None:
        if self.kp < 0:
            raise mpcism_mj.ConfigError(f"my_gain.kp must be >= 0, got {self.kp}")


class Proportional(mpcism_mj.SimpleController):
    def __init__(self, gain: MyGainConfig, u_bounds: np.ndarray) -> None:
        super().__init__(m=1)
        self.gain, self.lo, self.hi = gain, u_bounds[:, 0], u_bounds[:, 1]

    def law(self, t: float, x: np.ndarray) -> np.ndarray:
        return np.clip([-(self.gain.kp * x[0] + self.gain.kd * x[1])], self.lo, self.hi)


def build_proportional(config, parts):
    controller = Proportional(config.my_gain, parts.u_bounds)
    controller.dt = parts.schedule.dt
    return controller


@pytest.fixture
def my_gain():
    """The scheme 'p_gain' with its section [my_gain], registered for one test."""
    SCHEMES.names()  # the shipped ones first, so that the snapshot holds them
    saved = dict(SCHEMES._entries), dict(SCHEMES._traits)
    SCHEMES.add("p_gain", sections={"my_gain": MyGainConfig})(build_proportional)
    yield
    SCHEMES._entries.clear()
    SCHEMES._entries.update(saved[0])
    SCHEMES._traits.clear()
    SCHEMES._traits.update(saved[1])


def test_a_scheme_with_its_own_section_runs_from_a_dict_and_a_toml_file(my_gain, tmp_path):
    _, soft, m_soft = mpcism_mj.run({**SHORT, "scheme": "p_gain", "my_gain": {"kp": 0.5}})
    stack, stiff, m_stiff = mpcism_mj.run({**SHORT, "scheme": "p_gain", "my_gain": {"kp": 4}})
    assert stack.config.my_gain == MyGainConfig(kp=4.0)  # an integer is a number
    x0 = soft.trace["x"][0]
    # the first command is the law with the section's gains, not the defaults
    assert soft.trace["u"][0, 0] == pytest.approx(np.clip(-(0.5 * x0[0] + 0.5 * x0[1]), -2, 2))
    assert stiff.trace["u"][0, 0] == pytest.approx(np.clip(-(4.0 * x0[0] + 0.5 * x0[1]), -2, 2))
    assert m_soft["status"] == m_stiff["status"] == "ok"
    path = tmp_path / "p.toml"
    path.write_text('scheme = "p_gain"\n[sim]\nduration = 0.4\n[my_gain]\nkp = 4.0\n')
    _, from_file, _ = mpcism_mj.run(str(path))
    np.testing.assert_array_equal(from_file.trace["u"], stiff.trace["u"])


def test_the_section_is_parsed_like_a_shipped_one(my_gain):
    base = {**SHORT, "scheme": "p_gain"}
    cases = [
        ({"kq": 1.0}, "unknown key 'my_gain.kq'. Valid keys in [my_gain]: ['kd', 'kp']"),
        ({"kp": "stiff"}, "my_gain.kp must be a number, got 'stiff'"),
        ({"kp": -1.0}, "my_gain.kp must be >= 0, got -1.0"),
    ]
    for table, message in cases:
        with pytest.raises(mpcism_mj.ConfigError) as err:
            mpcism_mj.load_config({**base, "my_gain": table})
        assert str(err.value) == message
        assert "\n" not in str(err.value)
    with pytest.raises(mpcism_mj.ConfigError, match=r"^\[my_gain\] must be a table, got 3$"):
        mpcism_mj.load_config({**base, "my_gain": 3})


def test_the_section_given_to_another_scheme_is_refused_as_a_shipped_one_is(my_gain):
    with pytest.raises(mpcism_mj.ConfigError) as err:
        mpcism_mj.load_config({**SHORT, "my_gain": {"kd": 2.0}})
    assert str(err.value) == "my_gain.kd applies to scheme 'p_gain' only, not 'ism_mpc'"
    with pytest.raises(mpcism_mj.ConfigError) as err:  # and a shipped one to the new scheme
        mpcism_mj.load_config({**SHORT, "scheme": "p_gain", "tube": {"s_max": 10}})
    assert str(err.value) == "tube.s_max applies to scheme 'tube_mpc' only, not 'p_gain'"
    # running the file under another scheme drops the sections only its own scheme reads
    cfg = mpcism_mj.load_config(
        {**SHORT, "scheme": "p_gain", "my_gain": {"kd": 2.0}}, None, "tube_mpc"
    )
    assert cfg.scheme == "tube_mpc" and cfg.my_gain == MyGainConfig() and cfg.extra == ()


def test_the_resolved_configuration_lists_the_section_and_loads_back(my_gain):
    cfg = mpcism_mj.load_config({**SHORT, "scheme": "p_gain", "my_gain": {"kd": 2.0}})
    resolved = cfg.to_dict()
    assert resolved["my_gain"] == {"kp": 1.0, "kd": 2.0}
    assert config_mod.from_dict(resolved) == cfg
    assert mpcism_mj.load_config({**SHORT, "scheme": "p_gain"}).to_dict()["my_gain"] == {
        "kp": 1.0,
        "kd": 0.5,
    }
    assert "my_gain" not in mpcism_mj.load_config(SHORT).to_dict()  # another scheme's
    assert config_mod.section_owners()["my_gain"] == "p_gain"
    assert config_mod.sections_of("multirate") == ("discrete_ism", "allocation")
    with pytest.raises(AttributeError, match="Config has no section 'my_gian'"):
        cfg.my_gian  # noqa: B018


def test_the_shipped_schemes_declare_the_sections_they_read():
    assert config_mod.SCHEME_SECTIONS == {
        "discrete_ism": "multirate",
        "allocation": "multirate",
        "trigger": "event_triggered",
        "network": "event_triggered",
        "tube": "tube_mpc",
        "nmpc": "nmpc",
    }
    assert SCHEMES.traits("tube_mpc")["sections"] == {"tube": TubeConfig}


@dataclass(frozen=True)
class NoDefault:
    gain: float


@dataclass
class NotFrozen:
    gain: float = 1.0


@pytest.mark.parametrize(
    ("sections", "message"),
    [
        ({"mpc": MPCConfig}, r"declares section \[mpc\], a section every scheme reads"),
        ({"tube": TubeConfig}, r"declares section \[tube\], which scheme 'tube_mpc' declared"),
        ({"mine": NoDefault}, r"as NoDefault: its fields \['gain'\] have no default"),
        ({"mine": NotFrozen}, r"as NotFrozen: a section is a frozen dataclass"),
        ({"mine": dict}, r"a section is a frozen dataclass"),
        ({"name": MPCConfig}, r"declares section \[name\]: not a section name"),
    ],
)
def test_a_registration_that_breaks_the_sections_rules_is_refused(my_gain, sections, message):
    SCHEMES.add("bad", sections=sections)(build_proportional)
    with pytest.raises(ValueError, match=r"^scheme 'bad' declares section ") as err:
        mpcism_mj.load_config(SHORT)
    assert re.search(message, str(err.value)) and "\n" not in str(err.value)


def test_the_registry_imports_nothing_of_the_package_but_its_errors():
    tree = ast.parse((ROOT / "mpcism_mj" / "registry.py").read_text())
    imported = {
        node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module
    } | {a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names}
    assert {name for name in imported if name.startswith("mpcism_mj")} == {"mpcism_mj.errors"}
    probe = "import sys, mpcism_mj.registry; print(sorted(m for m in sys.modules if 'mpcism' in m))"
    loaded = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=ROOT
    ).stdout
    # the package's __init__ (lazy) brings its version only
    expected = ["mpcism_mj", "mpcism_mj._version", "mpcism_mj.errors", "mpcism_mj.registry"]
    assert loaded.strip() == str(expected)


def test_a_third_party_package_registers_through_the_entry_point_group(tmp_path, monkeypatch):
    """A module named by an entry point in ``mpcism_mj.plugins`` is imported at the first
    lookup and its scheme runs; a plugin that fails to import is named in the error."""
    (tmp_path / "their_plugin.py").write_text(
        "from dataclasses import dataclass\n"
        "import mpcism_mj\n\n\n"
        "@dataclass(frozen=True)\n"
        "class TheirGain:\n"
        "    kp: float = 1.0\n\n\n"
        "@mpcism_mj.SCHEMES.add('their_gain', sections={'their_gain': TheirGain})\n"
        "def build(config, parts):\n"
        "    raise NotImplementedError\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    plugin = metadata.EntryPoint("theirs", "their_plugin", registry.PLUGINS)
    monkeypatch.setattr(
        metadata, "entry_points", lambda group: [plugin] * (group == registry.PLUGINS)
    )
    SCHEMES.names()
    saved = dict(SCHEMES._entries), dict(SCHEMES._traits)
    monkeypatch.setattr(registry, "_state", "idle")  # a fresh process: look again
    try:
        assert "their_gain" in SCHEMES.names() and "ism_mpc" in SCHEMES.names()
        cfg = mpcism_mj.load_config({**SHORT, "scheme": "their_gain", "their_gain": {"kp": 3}})
        assert cfg.their_gain.kp == 3.0
        broken = metadata.EntryPoint("broken", "no_such_plugin_module", registry.PLUGINS)
        monkeypatch.setattr(metadata, "entry_points", lambda group: [broken])
        monkeypatch.setattr(registry, "_state", "idle")
        with pytest.raises(ImportError, match=r"entry point 'broken' \(no_such_plugin_module\)"):
            SCHEMES.names()
        assert registry._state == "idle"  # it tries again at the next lookup
    finally:
        SCHEMES._entries.clear()
        SCHEMES._entries.update(saved[0])
        SCHEMES._traits.clear()
        SCHEMES._traits.update(saved[1])
        registry._state = "done"


def test_a_config_with_its_own_section_pickles_and_copies(my_gain):
    import copy
    import pickle

    cfg = mpcism_mj.load_config({**SHORT, "scheme": "p_gain", "my_gain": {"kp": 2.0}})
    assert pickle.loads(pickle.dumps(cfg)) == cfg
    assert copy.deepcopy(cfg) == cfg
    assert dataclasses.replace(cfg, name="other").my_gain.kp == 2.0
