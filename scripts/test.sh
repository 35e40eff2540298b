#!/usr/bin/env bash
# Quick start 2: install everything the tests need and run the whole suite.
source "$(dirname "$0")/env.sh" dev
python -m pytest "$@"
