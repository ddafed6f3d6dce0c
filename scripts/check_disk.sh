#!/usr/bin/env bash
# Refuse `make install` before it starts when the disk cannot hold the virtual environment.
# usage: scripts/check_disk.sh NEED_MIB [DIR]   (exit 2 and one line when DIR has less free)
set -euo pipefail
need_mib=${1:?usage: check_disk.sh NEED_MIB [DIR]}
dir=${2:-.}
avail_kib=$(df -Pk "$dir" | awk 'NR == 2 {print $4}')
if [ "$avail_kib" -lt $((need_mib * 1024)) ]; then
    echo "error: make install needs about $need_mib MiB free in $(cd "$dir" && pwd) for .venv (torch and the rest); $((avail_kib / 1024)) MiB are free" >&2
    exit 2
fi
