"""The paper's evaluation (section IV, tasks A and B) through the daemon, for ``tools/evaluate``:
the task trajectories (``tasks``), driving and sampling the daemon (``runner``), the errors and
the tables' metrics (``metrics``), the paper's numbers (``paper``), the Markdown report
(``report``) and its figures (``figures``). Keys and definitions: docs/evaluate.md.
"""
