"""Each test binary's wall time from a `cargo test` log, slowest first.

Usage: test_times.py LOG [TOTAL_SECONDS]

cargo prints `Running <target> (<binary>)` before a binary and `test result: ... finished
in <t>s` after it; this pairs them, so that a CI log ends with where its time went.
"""

import re
import sys

RUNNING = re.compile(r"^\s+(?:Running|Doc-tests)\s+(.+?)(?:\s+\(.*\))?\s*$")
RESULT = re.compile(
    r"^test result: (\w+)\. (\d+) passed; (\d+) failed; (\d+) ignored;.*finished in ([\d.]+)s"
)


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    rows = []
    current = None
    with open(sys.argv[1], encoding="utf-8", errors="replace") as f:
        for line in f:
            m = RUNNING.match(line)
            if m:
                current = m.group(1)
                continue
            m = RESULT.match(line)
            if m and current is not None:
                status, passed, failed, ignored, secs = m.groups()
                rows.append((float(secs), current, status, int(passed), int(failed)))
                current = None
    rows.sort(reverse=True)
    print()
    print("test binaries by wall time:")
    print(f"{'seconds':>9}  {'passed':>6}  {'failed':>6}  binary")
    for secs, name, status, passed, failed in rows:
        mark = "" if status == "ok" else "  <- FAILED"
        print(f"{secs:9.1f}  {passed:6d}  {failed:6d}  {name}{mark}")
    total = sum(r[0] for r in rows)
    line = f"{total:9.1f}  {sum(r[3] for r in rows):6d}  {sum(r[4] for r in rows):6d}  all {len(rows)} binaries"
    print(line)
    if len(sys.argv) > 2:
        print(f"cargo test took {sys.argv[2]} s of wall time, the build included")
    return 0


if __name__ == "__main__":
    sys.exit(main())
