"""Sums a ``VLN_TEST_PROFILE`` log (tests/conftest.py) per test file: wall seconds and the part
JAX spent tracing / lowering / compiling, slowest first; with ``--functions``, also the jitted
functions that were compiled (persistent-cache misses of 1 s or more) per file, and the names
compiled in more than one file (candidates for sharing one configuration); with
``--write-durations FILE``, writes each file's wall seconds as JSON (tests/file_durations.json:
tests/conftest.py runs the longest files first, so the two xdist workers finish together). Usage:
    VLN_TEST_PROFILE=/tmp/prof.jsonl make test
    python tools/suite_profile.py /tmp/prof.jsonl [--functions] [--write-durations tests/file_durations.json]"""

import collections
import json
import sys


def main(path: str, functions: bool = False, top: int = 40, durations: str | None = None) -> None:
    tot: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    comp: dict[str, list] = collections.defaultdict(list)
    for line in open(path):
        r = json.loads(line)
        name = r["test"].split("::")[0]
        f = tot[name]
        for k in ("wall_s", "compile_s", "trace_s", "lower_s", "cache_hits"):
            f[k] += r.get(k, 0)
        comp[name] += r.get("compiles", [])
    rows = sorted(tot.items(), key=lambda kv: -kv[1]["wall_s"])
    if durations:
        with open(durations, "w") as f:
            json.dump({name: round(c["wall_s"], 1) for name, c in rows}, f, indent=1)
            f.write("\n")
    print(f"{'file':56s} {'wall_s':>8s} {'compile':>8s} {'trace':>8s} {'lower':>8s} {'hits':>5s}")
    for name, c in rows[:top]:
        print(f"{name:56s} {c['wall_s']:8.1f} {c['compile_s']:8.1f} {c['trace_s']:8.1f} {c['lower_s']:8.1f} "
              f"{c['cache_hits']:5d}")
    s = sum((c for c in tot.values()), collections.Counter())
    print(f"{'all ' + str(len(tot)) + ' files':56s} {s['wall_s']:8.1f} {s['compile_s']:8.1f} {s['trace_s']:8.1f} "
          f"{s['lower_s']:8.1f} {s['cache_hits']:5d}")
    if not functions:
        return
    where: dict[str, set] = collections.defaultdict(set)
    for name, _ in rows[:top]:
        fs = sorted(comp[name], key=lambda x: -x[1])
        if fs:
            print(f"\n{name}: " + ", ".join(f"{fn} {s:.0f}s" for fn, s in fs[:10]))
        for fn, _ in fs:
            where[fn].add(name)
    shared = {fn: ws for fn, ws in where.items() if len(ws) > 1}
    if shared:
        print("\ncompiled in more than one file:")
        for fn, ws in sorted(shared.items(), key=lambda kv: -len(kv[1])):
            print(f"  {fn}: {len(ws)} files")


if __name__ == "__main__":
    argv = sys.argv[2:]
    out = argv[argv.index("--write-durations") + 1] if "--write-durations" in argv else None
    main(sys.argv[1], functions="--functions" in argv, durations=out)
