"""desectctl: make one JSON-RPC call to desectd and print the result.

Exit status: 0 the call returned a result (printed as JSON on stdout);
1 the call returned a JSON-RPC error (``error <code>: <message>`` on stderr),
or the command line was unusable, or the call was sent but no usable answer
came (timeout, connection lost, garbage), so its outcome is unknown;
2 the daemon could not be reached at all, so nothing was sent.

A plain blocking socket client on purpose: it is one request and must start fast.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from collections.abc import Sequence
from typing import Any, NoReturn

from daemon.api import default_socket_path
from daemon.client import LineReader

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_UNREACHABLE = 2

_REQUEST_ID = 1


class _UsageError(Exception):
    """Raised instead of argparse's exit(2), since 2 means "cannot connect" here."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        raise _UsageError(message)


class _CallFailed(Exception):
    """The request was sent but no usable response arrived."""


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0:  # 0 would make the socket non-blocking; also rejects nan
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return value


def _build_parser() -> _Parser:
    parser = _Parser(
        prog="desectctl",
        description="Call one desectd API method and print its result as JSON.",
        epilog="exit status: 0 result, 1 JSON-RPC error / usage error / no answer, 2 cannot connect",
    )
    parser.add_argument(
        "--socket", metavar="PATH", default=default_socket_path(), help="daemon socket (default: %(default)s)"
    )
    parser.add_argument(
        "--timeout",
        metavar="S",
        type=_positive_float,
        default=30.0,
        help="seconds to wait for the result (default: %(default)s)",
    )
    parser.add_argument(
        "--follow",
        action="store_true",
        help="after the result, print each notification as a JSON line until Ctrl-C (for subscribe)",
    )
    parser.add_argument("method", metavar="METHOD")
    parser.add_argument("params", metavar="PARAMS_JSON", nargs="?", help="a JSON object or array")
    return parser


def _parse_params(text: str | None) -> Any:
    if text is None:
        return None
    try:
        params = json.loads(text)
    except ValueError as exc:
        raise _UsageError(f"PARAMS_JSON is not valid JSON: {exc}") from None
    if not isinstance(params, (dict, list)):
        raise _UsageError("PARAMS_JSON must be a JSON object or array")
    return params


def _parse_line(line: bytes) -> dict[str, Any]:
    try:
        message = json.loads(line)
    except ValueError as exc:
        raise _CallFailed(f"invalid response from daemon: {exc}") from None
    if not isinstance(message, dict):
        raise _CallFailed("invalid response from daemon: not a JSON object")
    return message


def _await_response(reader: LineReader, deadline: float, early: list[dict[str, Any]]) -> dict[str, Any]:
    """Read until our response; notifications seen meanwhile go to ``early``."""
    while True:
        line = reader.readline(deadline)
        if line is None:
            raise _CallFailed("connection closed by daemon before the response")
        message = _parse_line(line)
        if "method" in message:
            early.append(message)
        elif message.get("id") == _REQUEST_ID or (message.get("id") is None and "error" in message):
            # id null: the daemon could not read our request (e.g. too large)
            return message


def _print_notification(message: dict[str, Any]) -> None:
    print(json.dumps(message), flush=True)


def _follow(reader: LineReader, early: list[dict[str, Any]]) -> int:
    for message in early:
        _print_notification(message)
    while True:
        line = reader.readline(None)
        if line is None:
            print("desectctl: connection closed by daemon", file=sys.stderr)
            return EXIT_ERROR
        message = _parse_line(line)
        if "method" in message:
            _print_notification(message)


def _call(args: argparse.Namespace, params: Any) -> int:
    request: dict[str, Any] = {"jsonrpc": "2.0", "id": _REQUEST_ID, "method": args.method}
    if params is not None:
        request["params"] = params
    deadline = time.monotonic() + args.timeout
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(args.timeout)
        try:
            sock.connect(args.socket)
        except OSError as exc:
            print(f"desectctl: cannot connect to {args.socket}: {exc.strerror or exc}", file=sys.stderr)
            return EXIT_UNREACHABLE
        reader = LineReader(sock)
        early: list[dict[str, Any]] = []
        try:
            sock.sendall(json.dumps(request).encode() + b"\n")
            response = _await_response(reader, deadline, early)
        except TimeoutError:
            print(f"desectctl: no response within {args.timeout:g} s (the call may still complete)", file=sys.stderr)
            return EXIT_ERROR
        except _CallFailed as exc:
            print(f"desectctl: {exc}", file=sys.stderr)
            return EXIT_ERROR
        except OSError as exc:
            print(f"desectctl: connection to daemon failed: {exc}", file=sys.stderr)
            return EXIT_ERROR

        if "error" in response:
            error = response["error"]
            if not isinstance(error, dict):
                print("desectctl: invalid response from daemon: error is not an object", file=sys.stderr)
                return EXIT_ERROR
            print(f"error {error.get('code')}: {error.get('message')}", file=sys.stderr)
            if error.get("data") is not None:
                print(json.dumps(error["data"], indent=2), file=sys.stderr)
            return EXIT_ERROR
        print(json.dumps(response.get("result"), indent=2), flush=True)
        if not args.follow:
            return EXIT_OK
        try:
            return _follow(reader, early)
        except KeyboardInterrupt:
            return EXIT_OK
        except (_CallFailed, OSError) as exc:
            print(f"desectctl: {exc}", file=sys.stderr)
            return EXIT_ERROR


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``desectctl`` console script; returns the exit status."""
    try:
        args = _build_parser().parse_args(argv)
        params = _parse_params(args.params)
    except _UsageError as exc:
        print(f"desectctl: {exc}", file=sys.stderr)
        return EXIT_ERROR
    try:
        return _call(args, params)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
