"""Daemon configuration: sim.toml loads; every bad input is a ConfigError naming the file and
the dotted key; ``python -m daemon --check-config``."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from daemon.config import (
    AxisConfig,
    Config,
    ConfigError,
    default_sim_config_path,
    load_config,
    parse_config,
)

REPO = Path(__file__).resolve().parents[2]
SIM_TOML = REPO / "config" / "sim.toml"


@pytest.fixture(scope="module")
def sim_text() -> str:
    return SIM_TOML.read_text(encoding="utf-8")


def write(tmp_path: Path, text: str | bytes, name: str = "bad.toml") -> Path:
    """The config beside a copy of the e-stop key it names (relative to the file)."""
    for name in ("estop-sim.key", "registration-sim.toml"):       # files it names, beside it
        shutil.copy(REPO / "config" / name, tmp_path / name)
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text, encoding="utf-8")
    return p


def set_key(text: str, section: str, key: str, value: str) -> str:
    """Replace ``key = ...`` inside ``[section]`` (top level when section is '')."""
    lines = text.splitlines()
    current = ""
    for i, line in enumerate(lines):
        stripped = line.strip()
        if stripped.startswith("["):
            current = stripped.strip("[]")
            continue
        if current == section and re.match(rf"{re.escape(key)}\s*=", stripped):
            lines[i] = f"{key} = {value}"
            return "\n".join(lines) + "\n"
    raise AssertionError(f"{section}.{key} not in the file")


def add_key(text: str, section: str, line: str, occurrence: int = 0) -> str:
    """Insert ``line`` right after the ``occurrence``-th ``[section]``/``[[section]]`` header."""
    lines = text.splitlines()
    seen = 0
    for i, raw in enumerate(lines):
        if raw.strip() in (f"[{section}]", f"[[{section}]]"):
            if seen == occurrence:
                lines.insert(i + 1, line)
                return "\n".join(lines) + "\n"
            seen += 1
    raise AssertionError(f"no [{section}] #{occurrence}")


def axis_block(text: str, k: int) -> tuple[int, int]:
    """Line range of the k-th [[axes]] block."""
    lines = text.splitlines()
    starts = [i for i, ln in enumerate(lines) if ln.strip() == "[[axes]]"]
    end = starts[k + 1] if k + 1 < len(starts) else len(lines)
    return starts[k], end


def set_axis_key(text: str, k: int, key: str, value: str) -> str:
    lines = text.splitlines()
    start, end = axis_block(text, k)
    for i in range(start, end):
        if re.match(rf"{re.escape(key)}\s*=", lines[i].strip()):
            lines[i] = f"{key} = {value}"
            return "\n".join(lines) + "\n"
    raise AssertionError(f"axes[{k}].{key} not in the file")


def error_of(path: Path) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    return str(info.value)


# ------------------------------------------------------------------------- the good file
def test_sim_toml_loads() -> None:
    cfg = load_config(SIM_TOML)
    assert isinstance(cfg, Config)
    assert len(cfg.axes) == 7
    assert [a.node_id for a in cfg.axes] == [1, 2, 3, 4, 5, 6, 7]
    assert len({a.name for a in cfg.axes}) == 7
    assert cfg.bus.interface == "socketcand"
    assert cfg.bus.master_node_id == 127 and cfg.bus.master_node_id not in {1, 2, 3, 4, 5, 6, 7}
    assert cfg.bus.cycle_hz == 250.0 and cfg.cycle_period_s == pytest.approx(0.004)
    assert cfg.drives.abort_connection_option in (1, 2, 3)
    assert cfg.source == str(SIM_TOML)
    rot = cfg.axis("rotation")
    assert rot.unit == "deg" and rot.node_id == 5
    assert isinstance(rot.counts_per_unit, float)
    assert all(a.min_counts < a.max_counts for a in cfg.axes)
    with pytest.raises(KeyError):
        cfg.axis("nope")
    assert default_sim_config_path().resolve() == SIM_TOML.resolve()


def test_int_is_accepted_for_a_float_and_becomes_float(tmp_path: Path, sim_text: str) -> None:
    cfg = load_config(write(tmp_path, set_key(sim_text, "bus", "cycle_hz", "200")))
    assert cfg.bus.cycle_hz == 200.0 and isinstance(cfg.bus.cycle_hz, float)


def test_defaults_fill_omitted_sections() -> None:
    data = tomllib.loads(SIM_TOML.read_text())
    for key in ("bus", "drives", "api", "sim", "log_level"):
        data.pop(key)
    cfg = parse_config(data, str(SIM_TOML))
    assert cfg.bus.interface == "socketcan" and cfg.drives.abort_connection_option == 3
    assert cfg.source == str(SIM_TOML)


def test_axis_counts_rounds() -> None:
    ax = load_config(SIM_TOML).axis("prox_0")
    assert isinstance(ax, AxisConfig)
    assert ax.counts(1.0) == 22528 and ax.counts(-0.5) == -11264


# ------------------------------------------------------------------------- errors
def edit_cases() -> list[tuple[str, object, str]]:
    """(id, edit(text) -> text, dotted key the message must name)."""
    return [
        ("unknown top-level", lambda t: "colour = 1\n" + t, "colour"),
        ("unknown in bus", lambda t: add_key(t, "bus", "bitrat = 5"), "bus.bitrat"),
        ("unknown in drives", lambda t: add_key(t, "drives", "modee = 'csp'"), "drives.modee"),
        ("unknown in axes[2]", lambda t: add_key(t, "axes", "countz = 3", occurrence=2),
         "axes[2].countz"),
        ("cycle_hz out of range", lambda t: set_key(t, "bus", "cycle_hz", "5000"), "bus.cycle_hz"),
        ("abort option 0", lambda t: set_key(t, "drives", "abort_connection_option", "0"),
         "drives.abort_connection_option"),
        ("node_id out of range", lambda t: set_axis_key(t, 3, "node_id", "128"), "axes[3].node_id"),
        ("string for int", lambda t: set_key(t, "bus", "bitrate", '"fast"'), "bus.bitrate"),
        ("bool for int", lambda t: set_key(t, "bus", "master_node_id", "true"),
         "bus.master_node_id"),
        ("float for int", lambda t: set_key(t, "bus", "tpdo_wait_us", "2500.0"),
         "bus.tpdo_wait_us"),
        ("bool for float", lambda t: set_key(t, "bus", "cycle_hz", "true"), "bus.cycle_hz"),
        ("string for float", lambda t: set_key(t, "drives", "quick_stop_decel", '"200"'),
         "drives.quick_stop_decel"),
        ("nan", lambda t: set_key(t, "drives", "quick_stop_decel", "nan"),
         "drives.quick_stop_decel"),
        ("inf", lambda t: set_key(t, "drives", "following_error_window", "inf"),
         "drives.following_error_window"),
        ("-inf in axis", lambda t: set_axis_key(t, 0, "max_velocity", "-inf"),
         "axes[0].max_velocity"),
        ("nan in axis", lambda t: set_axis_key(t, 4, "counts_per_unit", "nan"),
         "axes[4].counts_per_unit"),
        ("bad literal", lambda t: set_key(t, "bus", "interface", '"can-over-carrier-pigeon"'),
         "bus.interface"),
        ("int for string", lambda t: set_key(t, "bus", "channel", "5"), "bus.channel"),
        ("duplicate node_id", lambda t: set_axis_key(t, 3, "node_id", "2"), "axes"),
        ("duplicate name", lambda t: set_axis_key(t, 1, "name", '"prox_0"'), "axes"),
        ("min >= max", lambda t: set_axis_key(t, 6, "min_counts", "90112"), "axes[6].min_counts"),
        ("master id is an axis", lambda t: set_key(t, "bus", "master_node_id", "5"),
         "bus.master_node_id"),
        ("missing axis key", lambda t: t.replace("max_acceleration = 50.0", ""),
         "axes[6].max_acceleration"),
        ("consumer heartbeat too short",
         lambda t: set_key(t, "bus", "consumer_heartbeat_ms", "40"), "bus.consumer_heartbeat_ms"),
    ]


CASES = edit_cases()


@pytest.mark.parametrize("edit,key", [(c[1], c[2]) for c in CASES], ids=[c[0] for c in CASES])
def test_error_names_file_and_dotted_key(tmp_path: Path, sim_text: str, edit, key: str) -> None:
    path = write(tmp_path, edit(sim_text))
    msg = error_of(path)
    assert str(path) in msg, msg
    assert re.search(rf"(^|[\s:]){re.escape(key)}(:|\s|$)", msg), f"{key!r} not named in: {msg}"


def test_unknown_key_lists_the_known_keys(tmp_path: Path, sim_text: str) -> None:
    msg = error_of(write(tmp_path, add_key(sim_text, "axes", "countz = 3", occurrence=2)))
    assert "axes[2].countz: unknown key" in msg
    assert "counts_per_unit" in msg and "node_id" in msg


@pytest.mark.parametrize("value,fragment", [
    ("5000", "outside"), ('"250"', "expected a number"), ("true", "expected a number"),
    ("nan", "finite"), ("inf", "finite"), ("9", "outside"),
])
def test_cycle_hz_messages(tmp_path: Path, sim_text: str, value: str, fragment: str) -> None:
    msg = error_of(write(tmp_path, set_key(sim_text, "bus", "cycle_hz", value)))
    assert "bus.cycle_hz" in msg and fragment in msg, msg


@pytest.mark.parametrize("value,fragment", [
    ('"1"', "expected an integer"), ("true", "expected an integer"),
    ("1.0", "expected an integer"), ("0", "outside"), ("4", "outside"),
])
def test_int_field_messages(tmp_path: Path, sim_text: str, value: str, fragment: str) -> None:
    msg = error_of(write(tmp_path, set_key(sim_text, "drives", "abort_connection_option", value)))
    assert "drives.abort_connection_option" in msg and fragment in msg, msg


def test_invalid_toml_names_the_file(tmp_path: Path, sim_text: str) -> None:
    path = write(tmp_path, sim_text + "\n[bus\n")
    msg = error_of(path)
    assert str(path) in msg and "not valid TOML" in msg


def test_duplicate_toml_key_is_invalid_toml(tmp_path: Path, sim_text: str) -> None:
    path = write(tmp_path, add_key(sim_text, "bus", "cycle_hz = 100.0"))
    msg = error_of(path)
    assert str(path) in msg and "TOML" in msg


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "does-not-exist.toml"
    msg = error_of(path)
    assert str(path) in msg and "cannot read" in msg


def test_directory_is_not_a_file(tmp_path: Path) -> None:
    msg = error_of(tmp_path)
    assert str(tmp_path) in msg and "cannot read" in msg


def test_non_utf8_file(tmp_path: Path, sim_text: str) -> None:
    path = write(tmp_path, sim_text.encode("utf-8").replace(b'"socketcand"', b'"socketc\xe4nd"'))
    msg = error_of(path)
    assert str(path) in msg and "TOML" in msg


@pytest.mark.parametrize("key,value", [("bus", 5), ("drives", "csp"), ("axes", {"name": "x"}),
                                       ("axes", [1])])
def test_wrong_shape_names_the_key(key: str, value: object) -> None:
    data = tomllib.loads(SIM_TOML.read_text())
    data[key] = value
    with pytest.raises(ConfigError) as info:
        parse_config(data, "shape.toml")
    msg = str(info.value)
    assert msg.startswith("shape.toml: ") and key in msg, msg


def test_no_axes(tmp_path: Path) -> None:
    path = write(tmp_path, "axes = []\n")
    msg = error_of(path)
    assert str(path) in msg and "axes" in msg


def test_config_error_is_a_value_error() -> None:
    assert issubclass(ConfigError, ValueError)
    with pytest.raises(ConfigError, match=r"<memory>: axes: missing required key"):
        parse_config({})


# ------------------------------------------------------------------------- CLI
def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "daemon", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=60)


def test_cli_check_config_ok() -> None:
    proc = run_cli("--check-config", str(SIM_TOML))
    assert proc.returncode == 0, proc.stderr
    assert "ok" in proc.stdout and "7 axes" in proc.stdout


def test_cli_check_config_bad_file(tmp_path: Path, sim_text: str) -> None:
    path = write(tmp_path, add_key(sim_text, "axes", "countz = 3", occurrence=2))
    proc = run_cli("--check-config", str(path))
    assert proc.returncode == 1
    assert "axes[2].countz" in proc.stderr and str(path) in proc.stderr
    assert "ok" not in proc.stdout


def test_missing_estop_key_file_is_named(tmp_path: Path, sim_text: str) -> None:
    p = tmp_path / "cfg.toml"
    p.write_text(sim_text, encoding="utf-8")          # no key copied beside it
    shutil.copy(REPO / "config" / "registration-sim.toml", tmp_path / "registration-sim.toml")
    with pytest.raises(ConfigError, match=r"safety\.estop\.key_file: .*estop-sim\.key does not"):
        load_config(p)
