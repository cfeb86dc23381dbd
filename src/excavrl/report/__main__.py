"""`python -m excavrl.report OUT_DIR`: the report of a run folder again, from its results.json."""

import sys

from .report import write_report


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m excavrl.report OUT_DIR  (the folder holding results.json)", file=sys.stderr)
        return 2
    report = write_report(argv[0], progress=lambda m: print(f"report: {m}", file=sys.stderr))
    for c in report["claims"]:
        print(f"claim {c['id']}: {c['verdict']}")
    print("\n".join(report["files"]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
