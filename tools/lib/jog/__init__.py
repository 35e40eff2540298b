"""``tools/jog``, the calibration terminal UI: the pure logic (``model``: selection, step,
jog windows, confirmations, the calibration band, identify and auto-reset plans) and the
prompt_toolkit application with its API workers (``tui``). Workflow and keys: docs/jog.md.
"""
