#!/usr/bin/env bash
# Start the router and every HTP service as separate processes (one log file each in
# out/logs/), wait until all are alive, print where the console is; Ctrl-C stops all.
# Arguments are passed to `htp up` (see `htp up --help`), e.g.
#   deploy/up.sh --scenario services/sim/scenarios/short_course_changed.toml --pilot synthetic
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/htp ] || ./deploy/setup.sh
exec .venv/bin/htp up "$@"
