"""JSON-lines logging for structlog and stdlib, with the journald priority prefix."""

from __future__ import annotations

import io
import json
import logging
import re
from collections.abc import Iterator
from datetime import datetime, timedelta
from typing import Any

import pytest
import structlog

from daemon.logs import configure_logging


@pytest.fixture(autouse=True)
def restore_logging(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Leave structlog and the root logger as the other tests expect them."""
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    config = structlog.get_config()
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
    structlog.configure(**config)


def lines(stream: io.StringIO) -> list[str]:
    return stream.getvalue().splitlines()


def records(stream: io.StringIO) -> list[dict[str, Any]]:
    return [json.loads(line) for line in lines(stream)]


def test_structlog_event_is_one_json_line() -> None:
    out = io.StringIO()
    configure_logging("info", stream=out)
    structlog.get_logger("daemon.supervisor").info("drive enabled", node=3, text="two\nlines")
    (line,) = lines(out)
    record = json.loads(line)
    assert record["event"] == "drive enabled"
    assert record["level"] == "info"
    assert record["logger"] == "daemon.supervisor"
    assert record["node"] == 3
    assert record["text"] == "two\nlines"
    assert record["timestamp"].endswith("Z")
    assert datetime.fromisoformat(record["timestamp"]).utcoffset() == timedelta(0)


def test_level_filters_structlog_events() -> None:
    out = io.StringIO()
    configure_logging("warning", stream=out)
    log = structlog.get_logger("x")
    log.debug("d")
    log.info("i")
    log.warning("w")
    log.error("e")
    assert [r["event"] for r in records(out)] == ["w", "e"]


def test_exceptions_are_rendered_inside_the_json() -> None:
    out = io.StringIO()
    configure_logging("info", stream=out)
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        structlog.get_logger("x").exception("sdo failed")
    (record,) = records(out)
    assert record["level"] == "error"
    assert "RuntimeError: boom" in record["exception"]


def test_stdlib_records_from_warning_up_join_the_same_output() -> None:
    out = io.StringIO()
    configure_logging("debug", stream=out)
    can_log = logging.getLogger("canopen.sdo.client")
    can_log.debug("hidden")
    can_log.info("hidden too")
    can_log.warning("No SDO response received for node %d", 3)
    logging.getLogger("can").error("bus error")
    first, second = records(out)
    assert first["event"] == "No SDO response received for node 3"
    assert first["level"] == "warning"
    assert first["logger"] == "canopen.sdo.client"
    assert first["timestamp"].endswith("Z")
    assert (second["event"], second["level"], second["logger"]) == ("bus error", "error", "can")


def test_stdlib_exception_is_rendered_inside_the_json() -> None:
    out = io.StringIO()
    configure_logging("info", stream=out)
    try:
        raise KeyError("0x6041")
    except KeyError:
        logging.getLogger("canopen.network").exception("callback failed")
    (record,) = records(out)
    assert record["event"] == "callback failed"
    assert "KeyError" in record["exception"]


def test_stdlib_threshold_follows_a_higher_level() -> None:
    out = io.StringIO()
    configure_logging("error", stream=out)
    logging.getLogger("can").warning("not shown")
    logging.getLogger("can").error("shown")
    assert [r["event"] for r in records(out)] == ["shown"]


def test_no_prefix_without_journal_stream() -> None:
    out = io.StringIO()
    configure_logging("info", stream=out)
    structlog.get_logger("x").info("plain")
    assert lines(out)[0].startswith("{")


def test_journal_priority_prefix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("JOURNAL_STREAM", "8:12345")
    out = io.StringIO()
    configure_logging("debug", stream=out)
    log = structlog.get_logger("x")
    log.debug("d")
    log.info("i")
    log.warning("w")
    log.error("e")
    log.critical("c")
    logging.getLogger("can").critical("stdlib c")
    logging.getLogger("can").warning("stdlib w")
    prefixes = []
    for line in lines(out):
        match = re.fullmatch(r"<(\d)>(\{.*\})", line)
        assert match, line
        json.loads(match.group(2))
        prefixes.append(int(match.group(1)))
    assert prefixes == [7, 6, 4, 3, 2, 2, 4]


def test_configure_is_idempotent() -> None:
    first, second = io.StringIO(), io.StringIO()
    log = structlog.get_logger("made.before.reconfiguring")
    configure_logging("info", stream=first)
    configure_logging("info", stream=second)
    configure_logging("info", stream=second)
    log.info("once")
    logging.getLogger("can").warning("also once")
    assert first.getvalue() == ""
    assert [r["event"] for r in records(second)] == ["once", "also once"]
    ours = [h for h in logging.getLogger().handlers if type(h).__module__ == "daemon.logs"]
    assert len(ours) == 1


def test_unknown_level_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown log level"):
        configure_logging("verbose", stream=io.StringIO())


def test_level_name_is_case_insensitive() -> None:
    out = io.StringIO()
    configure_logging("DEBUG", stream=out)
    structlog.get_logger("x").debug("d")
    assert records(out)[0]["level"] == "debug"
