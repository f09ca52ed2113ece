#!/usr/bin/env bash
# `make test`: ruff, the layer contract, the suite and the browser test each run, even when one
# before it fails; one line per part at the end, and the exit status fails if any part did.
# Usage: scripts/test_parts.sh VENV WORKERS "BROWSER_ENV" ["OTHER_ENV"]
# With OTHER_ENV, the tests that touch replays, fixtures, rollouts, exports and benches run once
# more under those variables (CI's "another machine"), beside the browser part: that part keeps
# about one core busy, so the group takes the other instead of slowing the suite.
set -uo pipefail
venv=${1:-.venv} workers=${2:-2} browser_env=${3:-} other_env=${4:-}
OTHER_TESTS=(tests/evaluation/test_replay.py tests/evaluation/test_fixture_determinism.py
             tests/evaluation/test_lerobot_export.py tests/pages/test_replay_panel.py tests/bench)
logs=$(mktemp -d)
names=() codes=()

part() {  # part NAME COMMAND...: run it, keep its output's last summary line and status
    local name=$1; shift
    echo "[test] $name: $*"
    "$@" 2>&1 | tee "$logs/$name.log"
    codes+=("${PIPESTATUS[0]}"); names+=("$name")
}

part ruff "$venv/bin/ruff" check .
part imports "$venv/bin/lint-imports"
# -rs prints every skipped test with its reason; whole files per worker (module fixtures once),
# in the order tests/conftest.py gives them (the files with a slow test first): xdist's own
# reorder, by test count, would hand out the two-minute files of one test last
part suite "$venv/bin/python" -m pytest -q -rs --durations=10 -n "$workers" --dist loadfile \
    --no-loadscope-reorder \
    --ignore=tests/pages/test_browser.py --ignore=tests/pages/test_browser_oidc.py
if [ -n "$other_env" ]; then
    echo "[test] other: env $other_env pytest ${OTHER_TESTS[*]} (beside the browser part)"
    # shellcheck disable=SC2086
    env $other_env "$venv/bin/python" -m pytest -q -rs -p no:cacheprovider "${OTHER_TESTS[@]}" \
        > "$logs/other.log" 2>&1 &
    other=$!
fi
# the real-browser tests in a process of their own (after the suite in one process it stalled)
# shellcheck disable=SC2086
part browser env $browser_env "$venv/bin/python" -m pytest -q -rs --timeout=600 \
    tests/pages/test_browser.py tests/pages/test_browser_oidc.py
if [ -n "$other_env" ]; then
    wait "$other"
    codes+=("$?"); names+=(other)
    cat "$logs/other.log"
fi

summary() {  # the part's own count line: pytest's totals, ruff's and lint-imports' verdicts
    grep -E "(passed|failed|errors?|skipped|no tests ran)\b.* in [0-9.]+s|All checks passed|Found [0-9]+ error|Contracts: " \
        "$logs/$1.log" | tail -n 1 | sed -E 's/=+//g; s/^ +| +$//g'
}
echo
echo "[test] summary"
status=0
for i in "${!names[@]}"; do
    verdict=passed
    [ "${codes[$i]}" = 0 ] || { verdict="FAILED (exit ${codes[$i]})"; status=1; }
    printf '[test] %-8s %-18s %s\n' "${names[$i]}" "$verdict" "$(summary "${names[$i]}")"
done
rm -rf "$logs"
exit "$status"
