"""The simulator's drive EDS: loadable by canopen, lint-clean, and Elmo-like where it matters."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from importlib.resources import as_file, files
from pathlib import Path

import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, datatypes

NODE_IDS = (1, 7)


@pytest.fixture(scope="module")
def eds_path() -> Iterator[Path]:
    # Through the package resources, so the test also proves the file ships as package data.
    with as_file(files("hal.sim") / "drive.eds") as path:
        yield path


def _var(od: canopen.ObjectDictionary, index: int, subindex: int = 0) -> ODVariable:
    var = od.get_variable(index, subindex)
    assert var is not None, f"0x{index:04X}:{subindex} missing"
    return var


def _default(od: canopen.ObjectDictionary, index: int, subindex: int = 0) -> object:
    return _var(od, index, subindex).default


def _variables(od: canopen.ObjectDictionary) -> Iterator[ODVariable]:
    for obj in od.values():
        if isinstance(obj, (ODArray, ODRecord)):
            yield from obj.values()
        else:
            yield obj


@pytest.mark.parametrize("node_id", NODE_IDS)
def test_cob_ids_follow_node_id(eds_path: Path, node_id: int) -> None:
    od = canopen.import_od(str(eds_path), node_id)
    assert _default(od, 0x1014) == 0x80 + node_id
    for n in range(4):
        assert _default(od, 0x1400 + n, 1) == 0x200 + 0x100 * n + node_id
        assert _default(od, 0x1800 + n, 1) == 0x180 + 0x100 * n + node_id


# index, subindex, data type, access, PDO-mappable
KEY_OBJECTS = [
    (0x1000, 0, datatypes.UNSIGNED32, "ro", False),
    (0x1001, 0, datatypes.UNSIGNED8, "ro", True),
    (0x1003, 0, datatypes.UNSIGNED8, "rw", False),
    (0x1003, 1, datatypes.UNSIGNED32, "ro", False),
    (0x1005, 0, datatypes.UNSIGNED32, "rw", False),
    (0x1008, 0, datatypes.VISIBLE_STRING, "const", False),
    (0x1014, 0, datatypes.UNSIGNED32, "rw", False),
    (0x1016, 1, datatypes.UNSIGNED32, "rw", False),
    (0x1017, 0, datatypes.UNSIGNED16, "rw", False),
    (0x1018, 1, datatypes.UNSIGNED32, "ro", False),
    (0x1029, 1, datatypes.UNSIGNED8, "rw", False),
    (0x1400, 2, datatypes.UNSIGNED8, "rw", False),
    (0x1600, 8, datatypes.UNSIGNED32, "rw", False),
    (0x1800, 5, datatypes.UNSIGNED16, "rw", False),
    (0x1A03, 8, datatypes.UNSIGNED32, "rw", False),
    (0x2F21, 0, datatypes.UNSIGNED32, "rw", False),
    (0x2F22, 0, datatypes.UNSIGNED16, "rw", False),
    (0x6007, 0, datatypes.INTEGER16, "rw", False),
    (0x603F, 0, datatypes.UNSIGNED16, "ro", True),
    (0x6040, 0, datatypes.UNSIGNED16, "rw", True),
    (0x6041, 0, datatypes.UNSIGNED16, "ro", True),
    (0x605A, 0, datatypes.INTEGER16, "rw", False),
    (0x605E, 0, datatypes.INTEGER16, "rw", False),
    (0x6060, 0, datatypes.INTEGER8, "rw", True),
    (0x6061, 0, datatypes.INTEGER8, "ro", True),
    (0x6064, 0, datatypes.INTEGER32, "ro", True),
    (0x6065, 0, datatypes.UNSIGNED32, "rw", False),
    (0x6066, 0, datatypes.UNSIGNED16, "rw", False),
    (0x606C, 0, datatypes.INTEGER32, "ro", True),
    (0x6077, 0, datatypes.INTEGER16, "ro", True),
    (0x607A, 0, datatypes.INTEGER32, "rw", True),
    (0x607D, 1, datatypes.INTEGER32, "rw", False),
    (0x607D, 2, datatypes.INTEGER32, "rw", False),
    (0x6081, 0, datatypes.UNSIGNED32, "rw", True),
    (0x6085, 0, datatypes.UNSIGNED32, "rw", False),
    (0x6098, 0, datatypes.INTEGER8, "rw", False),
    (0x6099, 2, datatypes.UNSIGNED32, "rw", False),
    (0x609A, 0, datatypes.UNSIGNED32, "rw", False),
    (0x60C2, 1, datatypes.UNSIGNED8, "rw", False),
    (0x60C2, 2, datatypes.INTEGER8, "rw", False),
    (0x60FF, 0, datatypes.INTEGER32, "rw", True),
    (0x6502, 0, datatypes.UNSIGNED32, "ro", False),
]


@pytest.mark.parametrize("node_id", NODE_IDS)
def test_key_objects_have_expected_type_and_access(eds_path: Path, node_id: int) -> None:
    od = canopen.import_od(str(eds_path), node_id)
    for index, subindex, data_type, access, mappable in KEY_OBJECTS:
        var = _var(od, index, subindex)
        assert (var.data_type, var.access_type, var.pdo_mappable) == (
            data_type,
            access,
            mappable,
        ), f"0x{index:04X}:{subindex}"


def test_object_structure(eds_path: Path) -> None:
    od = canopen.import_od(str(eds_path), 3)
    for index in (0x1003, 0x1016, 0x1029, 0x607D, 0x6099):
        assert isinstance(od[index], ODArray), f"0x{index:04X}"
    for index in (0x1018, 0x60C2, *range(0x1400, 0x1404), *range(0x1A00, 0x1A04)):
        assert isinstance(od[index], ODRecord), f"0x{index:04X}"
    for index, subindices in [
        *((0x1600 + n, list(range(9))) for n in range(4)),
        *((0x1A00 + n, list(range(9))) for n in range(4)),
        *((0x1400 + n, [0, 1, 2]) for n in range(4)),
        *((0x1800 + n, [0, 1, 2, 3, 5]) for n in range(4)),
        (0x1003, list(range(9))),
    ]:
        obj = od[index]
        assert isinstance(obj, (ODArray, ODRecord))
        assert sorted(obj.subindices) == subindices, f"0x{index:04X}"
    assert od.device_information.nr_of_RXPDO == 4
    assert od.device_information.nr_of_TXPDO == 4


def test_defaults_are_those_of_an_unconfigured_elmo(eds_path: Path) -> None:
    od = canopen.import_od(str(eds_path), 3)
    assert _default(od, 0x6007) == 0  # no action when the master disappears
    assert _default(od, 0x1016, 0) == 1
    assert _default(od, 0x1016, 1) == 0  # no heartbeat consumer
    assert _default(od, 0x1017) == 0
    assert _default(od, 0x1029, 1) == 1  # no NMT state change on communication error
    assert _default(od, 0x605A) == 2
    assert _default(od, 0x2F21) == 0x7F


def test_identity_and_profile(eds_path: Path) -> None:
    od = canopen.import_od(str(eds_path), 3)
    info = od.device_information
    assert _default(od, 0x1000) == 0x00020192
    assert _default(od, 0x1018, 1) == 0x9A == info.vendor_number
    assert _default(od, 0x1018, 2) == info.product_number
    assert _default(od, 0x1018, 3) == info.revision_number
    modes = _default(od, 0x6502)
    assert modes == 0x81          # what the simulation implements: PP and CSP
    assert isinstance(modes, int)
    for bit in (0, 7):  # PP, CSP
        assert modes & (1 << bit)


def test_every_variable_is_readable_from_a_local_node(eds_path: Path) -> None:
    node = canopen.LocalNode(3, str(eds_path))
    for var in _variables(node.object_dictionary):
        assert var.default is not None, f"0x{var.index:04X}:{var.subindex} has no default"
        data = node.get_data(var.index, var.subindex)  # raises SdoAbortedError 0x060A0023 if not
        assert var.decode_raw(data) == var.default


def test_default_pdo_maps_are_elmo_like_not_cia402_predefined(eds_path: Path) -> None:
    network = canopen.Network()
    network.connect(interface="virtual", channel="test_eds")
    try:
        node = canopen.LocalNode(3, str(eds_path))
        network.add_node(node)
        node.rpdo.read(from_od=True)  # type: ignore[no-untyped-call]
        node.tpdo.read(from_od=True)  # type: ignore[no-untyped-call]
        rpdo = [[v.index for v in node.rpdo[n].map] for n in range(1, 5)]
        tpdo = [[v.index for v in node.tpdo[n].map] for n in range(1, 5)]
        assert rpdo == [[0x6040], [], [], []]
        assert tpdo == [[0x6041], [], [], []]
        assert node.rpdo[1].trans_type == 255
        assert node.tpdo[1].trans_type == 0
        assert node.tpdo[1].cob_id == 0x183
        assert all(node.rpdo[n].enabled and node.tpdo[n].enabled for n in range(1, 5))
    finally:
        network.disconnect()


def _dcfchk() -> str:
    found = shutil.which("dcfchk") or shutil.which("dcfchk", path=os.path.dirname(sys.executable))
    assert found, "dcfchk not found: install the dev extra (dcf-tools)"
    return found


def test_dcfchk_accepts_the_eds(eds_path: Path) -> None:
    result = subprocess.run(
        [_dcfchk(), "-n", "3", str(eds_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        # dcfchk reports findings as Python warnings: make sure none is filtered away.
        env={**os.environ, "PYTHONWARNINGS": "default"},
    )
    assert result.returncode == 0, result.stderr
    assert result.stderr == "", result.stderr
