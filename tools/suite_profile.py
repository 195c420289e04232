"""Sums a ``VLN_TEST_PROFILE`` log (tests/conftest.py) per test file: wall seconds and the part
JAX spent tracing / lowering / compiling, slowest first. Usage:
    VLN_TEST_PROFILE=/tmp/prof.jsonl make test; python tools/suite_profile.py /tmp/prof.jsonl"""

import collections
import json
import sys


def main(path: str, top: int = 40) -> None:
    tot: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for line in open(path):
        r = json.loads(line)
        f = tot[r["test"].split("::")[0]]
        for k in ("wall_s", "compile_s", "trace_s", "lower_s"):
            f[k] += r[k]
    rows = sorted(tot.items(), key=lambda kv: -kv[1]["wall_s"])
    print(f"{'file':60s} {'wall_s':>8s} {'compile':>8s} {'trace':>8s} {'lower':>8s}")
    for name, c in rows[:top]:
        print(f"{name:60s} {c['wall_s']:8.1f} {c['compile_s']:8.1f} {c['trace_s']:8.1f} {c['lower_s']:8.1f}")
    s = sum((c for c in tot.values()), collections.Counter())
    print(f"{'all ' + str(len(tot)) + ' files':60s} {s['wall_s']:8.1f} {s['compile_s']:8.1f} {s['trace_s']:8.1f} "
          f"{s['lower_s']:8.1f}")


if __name__ == "__main__":
    main(sys.argv[1])
