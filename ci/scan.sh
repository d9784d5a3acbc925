#!/usr/bin/env bash
# One sfmaudit scan for CI: inputs in SFMAUDIT_* variables (the action and the GitLab template
# pass them), outputs to $GITHUB_OUTPUT when it is set. It never fails itself: the exit code is
# an output, so the report is uploaded before the gate step fails the job.
set -uo pipefail
report="${SFMAUDIT_REPORT:-sfmaudit-report}"
args=(scan "$SFMAUDIT_MAP" -o "$report" --size "${SFMAUDIT_SIZE:-256}")
args+=(--markdown "$report.md" --artifact "${SFMAUDIT_ARTIFACT:-sfmaudit-report}")
[ -n "${SFMAUDIT_FAIL_ON:-}" ] && args+=(--fail-on "$SFMAUDIT_FAIL_ON")
[ -n "${SFMAUDIT_BASELINE:-}" ] && args+=(--baseline "$SFMAUDIT_BASELINE")
[ -n "${SFMAUDIT_MAX_CAMERAS:-}" ] && args+=(--max-cameras "$SFMAUDIT_MAX_CAMERAS")
[ -n "${SFMAUDIT_TIME_BUDGET:-}" ] && args+=(--time-budget "$SFMAUDIT_TIME_BUDGET")
code=0
sfmaudit "${args[@]}" || code=$?
verdict=$(python3 - "$report/summary.json" 2>/dev/null <<'PY' || echo unscored
import json, sys
summary = json.load(open(sys.argv[1]))
print((summary["variants"][0] if "variants" in summary else summary)["verdict"])
PY
)
if [ -n "${GITHUB_OUTPUT:-}" ]; then
    echo "exit-code=$code" >> "$GITHUB_OUTPUT"
    echo "verdict=$verdict" >> "$GITHUB_OUTPUT"
fi
echo "sfmaudit: $verdict (exit $code)"
echo "$code" > "$report.exit"
exit 0
