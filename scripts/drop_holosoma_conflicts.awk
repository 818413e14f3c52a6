# Filters pip's output in `make install`: drops the "holosoma-inference V requires X, which
# is not installed." lines (holosoma-inference is installed with --no-deps on purpose: we
# only read the ONNX policies it ships) and passes every other line through unchanged.
# pip's "ERROR: pip's dependency resolver ..." header that precedes such a list is printed
# only when another conflict follows it, so a real conflict still shows with its header.
# The exit status is pip's: the Makefile runs this in a pipeline with `set -o pipefail`.
BEGIN { held = "" }
/^ERROR: pip's dependency resolver does not currently take into account/ { held = $0; next }
/^holosoma-inference [^ ]+ requires .+, which is not installed\.$/ { next }
{
    if (held != "") {
        # A conflict line after the header: show the header with it. Anything else ends
        # the (all-expected) conflict list and the header is dropped.
        if ($0 ~ /^[^ ]+ [^ ]+ (requires|has requirement) /) print held
        held = ""
    }
    print
    fflush()
}
