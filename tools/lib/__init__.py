"""Shared code of the executables in tools/ (not installed; tools put this folder on sys.path)."""
