# Timed steps for scripts/test and .ci/run (sourced, not run).
#
#   step NAME CMD [ARG...]   runs CMD, then prints "-- NAME: 1m 23s (ok)" (or the exit code)
#   step_summary             prints every step recorded so far with its time, and the total
#                            (the outermost script does so by itself when it exits)
#
# Steps nest: a script run inside a step records its own steps one level deeper. Every step is
# appended, as "SECONDS<TAB>DEPTH<TAB>EXIT<TAB>NAME", to the file named by QBATCH_STEP_TIMES,
# which the outermost script creates and which nested scripts inherit; the summary reads it
# back, so the CI log ends with one table of the whole run.

if [ -z "${QBATCH_STEP_TIMES:-}" ]; then
    QBATCH_STEP_TIMES="$(mktemp "${TMPDIR:-/tmp}/qbatch-steps.XXXXXX")"
    QBATCH_STEP_DEPTH=0
    qbatch_steps_owner=1
    qbatch_steps_started=$SECONDS
    export QBATCH_STEP_TIMES QBATCH_STEP_DEPTH
else
    qbatch_steps_owner=0
fi

# "83" -> "1m 23s"
duration() {
    local s=$1
    if [ "$s" -ge 60 ]; then printf '%dm %02ds' $((s / 60)) $((s % 60)); else printf '%ds' "$s"; fi
}

step() {
    local name=$1 depth=${QBATCH_STEP_DEPTH:-0} started=$SECONDS rc=0
    shift
    echo "== $name"
    QBATCH_STEP_DEPTH=$((depth + 1)) "$@" || rc=$?
    local took=$((SECONDS - started)) verdict=ok
    [ "$rc" -eq 0 ] || verdict="failed, exit $rc"
    echo "-- $name: $(duration "$took") ($verdict)"
    printf '%s\t%s\t%s\t%s\n' "$took" "$depth" "$rc" "$name" >>"$QBATCH_STEP_TIMES"
    return "$rc"
}

# The table of steps, children before the step that holds them (the order they finished in).
step_summary() {
    echo "== step times"
    local took depth rc name indent
    while IFS=$'\t' read -r took depth rc name; do
        indent=$(printf '%*s' $((depth * 2)) '')
        [ "$rc" -eq 0 ] && rc="" || rc="  (failed, exit $rc)"
        printf '%10s  %s%s%s\n' "$(duration "$took")" "$indent" "$name" "$rc"
    done <"$QBATCH_STEP_TIMES"
    if [ "$qbatch_steps_owner" = 1 ]; then
        printf '%10s  %s\n' "$(duration $((SECONDS - qbatch_steps_started)))" "total"
    fi
}

# The outermost script prints the table when it exits, whether its steps passed or not, and
# removes the file.
if [ "$qbatch_steps_owner" = 1 ]; then
    trap 'step_summary; rm -f "$QBATCH_STEP_TIMES"' EXIT
fi
