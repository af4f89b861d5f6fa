#!/usr/bin/env bash
# What the log tool's test needs, installed here so a fresh machine runs it: a small virtualenv with
# the third-party MCAP and rosbag2 writers and readers from PyPI (mcap, mcap-ros2-support, rosbags,
# mcap-protobuf-support with Foxglove's protobuf schemas). Idempotent: a venv that imports them is kept.
# Usage: tests/log/setup.sh VENV
set -euo pipefail
venv=${1:?usage: tests/log/setup.sh VENV}
here=$(cd "$(dirname "$0")" && pwd)
check='import mcap, mcap_ros2, rosbags, mcap_protobuf, foxglove_schemas_protobuf, numpy, PIL'
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "$check" 2>/dev/null; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q --disable-pip-version-check -r "$here/requirements.txt"
    "$venv/bin/python" -c "$check"
fi
