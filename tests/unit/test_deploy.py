"""Static checks of the deployment files: the systemd unit, the udev rules, the sim e-stop key."""

from __future__ import annotations

import configparser
import re
import shlex
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy" / "desectd.service"
UDEV_RULES = ROOT / "deploy" / "99-desectbot.rules"
SIM_KEY = ROOT / "config" / "estop-sim.key"


class _MultiValueDict(dict):  # type: ignore[type-arg]
    """Keeps every value of a repeated key (systemd allows them, e.g. ExecStartPre=).

    configparser stores each value being parsed as a list of lines; a repeated key adds its
    lines to the earlier ones instead of replacing them. The joined value is then
    newline-separated, one line per assignment.
    """

    def __setitem__(self, key: str, value: Any) -> None:
        if isinstance(value, list) and key in self and isinstance(self[key], list):
            self[key].extend(value)
        else:
            super().__setitem__(key, value)


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """Section -> key -> list of values in file order, with systemd's empty-value reset."""
    parser = configparser.RawConfigParser(strict=False, interpolation=None,
                                          dict_type=_MultiValueDict, empty_lines_in_values=False)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # keys are case-sensitive
    parser.read_string(path.read_text(encoding="utf-8"), source=str(path))
    unit: dict[str, dict[str, list[str]]] = {}
    for section in parser.sections():
        keys: dict[str, list[str]] = {}
        for key, joined in parser.items(section):
            values: list[str] = []
            for value in joined.split("\n"):
                if value == "":
                    values.clear()          # "Key=" empties the list in systemd
                else:
                    values.append(value)
            keys[key] = values
        unit[section] = keys
    return unit


@pytest.fixture(scope="module")
def unit() -> dict[str, dict[str, list[str]]]:
    return parse_unit(UNIT)


def one(unit: dict[str, dict[str, list[str]]], section: str, key: str) -> str:
    values = unit[section].get(key, [])
    assert values, f"[{section}] {key}= is not set"
    return values[-1]


def test_parser_keeps_repeated_keys(tmp_path: Path) -> None:
    path = tmp_path / "x.service"
    path.write_text("[Service]\nExecStartPre=a\nExecStartPre=b\nExecStartPre=\nExecStartPre=c\n"
                    "Type=simple\nType=notify\n")
    parsed = parse_unit(path)
    assert parsed["Service"]["ExecStartPre"] == ["c"]
    assert parsed["Service"]["Type"] == ["simple", "notify"]


def test_unit_sections(unit: dict[str, dict[str, list[str]]]) -> None:
    assert set(unit) == {"Unit", "Service", "Install"}
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def test_unit_is_notify_with_watchdog(unit: dict[str, dict[str, list[str]]]) -> None:
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") == "main"
    watchdog = one(unit, "Service", "WatchdogSec")
    assert re.fullmatch(r"\d+(\.\d+)?(ms|s|min)?", watchdog), watchdog
    assert watchdog not in ("0", "0s", "infinity")


def test_unit_restarts_on_failure(unit: dict[str, dict[str, list[str]]]) -> None:
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Service", "RestartSec")
    assert int(one(unit, "Unit", "StartLimitBurst")) >= 1
    assert one(unit, "Unit", "StartLimitIntervalSec")


def test_exec_start_runs_desectd_with_config(unit: dict[str, dict[str, list[str]]]) -> None:
    starts = unit["Service"]["ExecStart"]
    assert len(starts) == 1, "Type=notify allows exactly one ExecStart="
    argv = shlex.split(starts[0])
    assert Path(argv[0]).is_absolute() and Path(argv[0]).name == "desectd"
    assert "--config" in argv
    config = argv[argv.index("--config") + 1]
    assert config.endswith(".toml") and Path(config).is_absolute()
    assert "--api-socket" in argv
    socket = argv[argv.index("--api-socket") + 1]
    run_dir = one(unit, "Service", "RuntimeDirectory")
    assert Path(socket).parent == Path("/run") / run_dir


def test_can_bring_up_runs_privileged(unit: dict[str, dict[str, list[str]]]) -> None:
    pre = unit["Service"].get("ExecStartPre", [])
    assert pre, "no ExecStartPre= brings up can0"
    for command in pre:
        prefix = re.match(r"[-+@:!]*", command).group()  # type: ignore[union-attr]
        assert "+" in prefix, f"needs root for ip link: {command}"
    joined = " ".join(pre)
    assert "bitrate 1000000" in joined
    assert re.search(r"ip link set can0 up$", pre[-1])


def test_unit_has_no_inline_comments() -> None:
    """systemd has no inline comments: a '#' after a value would become part of it."""
    for number, line in enumerate(UNIT.read_text(encoding="utf-8").splitlines(), 1):
        if "=" in line and not line.lstrip().startswith(("#", ";")):
            assert " #" not in line and " ;" not in line, f"line {number}: {line}"


def test_sim_key_file() -> None:
    text = SIM_KEY.read_text(encoding="utf-8")
    assert "SIMULATION ONLY" in text
    lines = [line for line in text.splitlines() if line.strip() and not line.startswith("#")]
    assert len(lines) == 1, lines
    assert re.fullmatch(r"[0-9a-f]{64}", lines[0]), lines[0]
    assert len(bytes.fromhex(lines[0])) == 32


_UDEV_PAIR = re.compile(
    r'(?P<key>[A-Z_]+)(\{(?P<attr>[^}]+)\})?\s*(?P<op>==|!=|\+=|-=|:=|=)\s*"(?P<value>[^"]*)"')
_UDEV_MATCH_KEYS = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "NAME", "SYMLINK", "SUBSYSTEM",
                    "SUBSYSTEMS", "DRIVER", "DRIVERS", "ATTR", "ATTRS", "SYSCTL", "ENV", "CONST",
                    "TAG", "TAGS", "TEST", "PROGRAM", "RESULT"}
_UDEV_ASSIGN_KEYS = {"NAME", "SYMLINK", "OWNER", "GROUP", "MODE", "SECLABEL", "ATTR", "SYSCTL",
                     "ENV", "TAG", "RUN", "LABEL", "GOTO", "IMPORT", "OPTIONS"}


def udev_rules() -> list[tuple[int, list[re.Match[str]]]]:
    rules = []
    for number, line in enumerate(UDEV_RULES.read_text(encoding="utf-8").splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        assert not stripped.endswith("\\"), f"line {number}: keep each rule on one line"
        pairs = []
        for part in stripped.split(","):
            m = _UDEV_PAIR.fullmatch(part.strip())
            assert m, f"line {number}: malformed key/operator/value {part.strip()!r}"
            pairs.append(m)
        rules.append((number, pairs))
    return rules


def test_udev_rules_are_well_formed() -> None:
    rules = udev_rules()
    assert rules, "no active rule"
    for number, pairs in rules:
        ops = [m["op"] for m in pairs]
        assert any(op in ("==", "!=") for op in ops), f"line {number}: matches nothing"
        assert any(op not in ("==", "!=") for op in ops), f"line {number}: assigns nothing"
        for m in pairs:
            known = _UDEV_MATCH_KEYS if m["op"] in ("==", "!=") else _UDEV_ASSIGN_KEYS
            assert m["key"] in known, f"line {number}: {m['key']} cannot be used with {m['op']}"
            if m["key"] == "MODE":
                assert re.fullmatch(r"0[0-7]{3}", m["value"]), f"line {number}: MODE"


def test_udev_rules_cover_the_devices() -> None:
    assigned = {(m["key"], m["value"]) for _, pairs in udev_rules() for m in pairs
                if m["op"] not in ("==", "!=")}
    assert ("NAME", "can0") in assigned
    assert ("SYMLINK", "ndi-aurora") in assigned
    assert ("GROUP", "dialout") in assigned and ("GROUP", "plugdev") in assigned
