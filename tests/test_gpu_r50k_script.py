"""``tools/gpu_r50k.sh`` (issue 6's 50k row on the GPU machine) on this CPU, with its chain
replaced by a stand-in command (``R50K_PIPELINE``): the first call starts the chain in its own
process session and returns while it runs, a later call watches the same process and packs its
run folder, a finished chain's exit status comes back on every later call, a chain found dead
without a status is started again, and the chain runs from a snapshot of the tree with the
row's flags. A mistake here costs a whole session of GPU time, so it is checked before one."""

import os
import subprocess
import sys
import tarfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "tools", "gpu_r50k.sh")
# the stand-in chain: where it runs and the flags it was given, then a wait for WORK/go (and
# 2 s more, so the call after it still finds it running) and exit 3
CHAIN = ('pwd > "$RUN/where.log"; echo "$TRAIN_ARGS|$GEN_ARGS|$TBUCKETS|$AGENTS." >> "$RUN/where.log"; '
         'while [ ! -e "$WORK/go" ]; do sleep 0.1; done; sleep 2; echo chain done > "$RUN/chain.log"; exit 3')


def call(tmp_path, wait_s: str, out: str, **env: str) -> subprocess.CompletedProcess:
    e = dict(os.environ, WORK=str(tmp_path / "work"), RUN=str(tmp_path / "run"), E="4", POLL_S="1",
             SITE=str(tmp_path / "no_site"), CACHE=str(tmp_path / "no_cache"), R50K_PIPELINE=CHAIN,
             PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"], **env)
    return subprocess.run(["bash", SCRIPT, str(tmp_path / out), wait_s], cwd=ROOT, env=e,
                          capture_output=True, text=True, timeout=120)


def names(tgz) -> list[str]:
    with tarfile.open(tgz) as t:
        return t.getnames()


def test_chain_runs_on_between_calls_and_its_status_comes_back(tmp_path):
    p = call(tmp_path, "1", "out1")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "pipeline started" in p.stdout and "still running" in p.stdout, p.stdout
    work = tmp_path / "work"
    pid = int((work / "pipeline" / "pid").read_text())
    os.kill(pid, 0)  # the chain outlived the call that started it
    where = (tmp_path / "run" / "where.log").read_text().splitlines()
    assert where[0] == str(work / "pipeline" / "src")  # a snapshot, not the tree a later call replaces
    assert (work / "pipeline" / "src" / "tools" / "gpu_reproduce.sh").exists()
    assert not (work / "pipeline" / "src" / ".git").exists()
    assert where[1] == ("--val-fraction 0.02 --val-every 300 --t-bucket-edges 40,72,160 --t-max 160 "
                        "--frames rerender |--chunk 8192 |3|."), where[1]
    assert "run/where.log" in names(tmp_path / "out1" / "r50k.tgz")

    (work / "go").touch()
    p = call(tmp_path, "30", "out2")
    assert f"is running (pid {pid}): watching it" in p.stdout, p.stdout
    assert p.returncode == 3 and "finished rc=3" in p.stdout, p.stdout
    assert {"run/chain.log", "run/pipeline.out"} <= set(names(tmp_path / "out2" / "r50k.tgz"))

    p = call(tmp_path, "30", "out3")  # nothing started again: the status is reported
    assert p.returncode == 3 and "finished in an earlier call (rc=3)" in p.stdout, p.stdout
    assert int((work / "pipeline" / "pid").read_text()) == pid


def test_chain_dead_without_status_is_started_again(tmp_path):
    work = tmp_path / "work"
    (work / "pipeline").mkdir(parents=True)
    dead = subprocess.Popen(["true"])
    dead.wait()
    (work / "pipeline" / "pid").write_text(str(dead.pid))
    (work / "pipeline" / "log").write_text("the killed chain's log\n")
    (work / "go").touch()
    p = call(tmp_path, "30", "out", N="20", ITERS="7", GEN_B="3", EDGES="16,24", TMAX="30")
    assert "stopped without an exit status: starting it again" in p.stdout, p.stdout
    assert p.returncode == 3 and "finished rc=3" in p.stdout, p.stdout
    assert (work / "pipeline.prev.log").read_text() == "the killed chain's log\n"
    where = (tmp_path / "run" / "where.log").read_text().splitlines()
    assert where[1] == ("--val-fraction 0.02 --val-every 7 --t-bucket-edges 16,24 --t-max 30 "
                        "--frames rerender |--chunk 6 |2|."), where[1]


def test_bad_numbers_are_refused_by_name(tmp_path):
    p = call(tmp_path, "ten", "out")
    assert p.returncode == 2 and "WAIT_S=ten: must be a whole number" in p.stdout, p.stdout
    p = call(tmp_path, "5", "out", GEN_B="4k")
    assert p.returncode == 2 and "GEN_B=4k: must be a whole number" in p.stdout, p.stdout
    p = call(tmp_path, "5", "out", EDGES="40;72")
    assert p.returncode == 2 and "EDGES=40;72: must be comma-separated whole numbers" in p.stdout, p.stdout
    assert not (tmp_path / "work" / "pipeline").exists()


def test_waits_no_longer_than_asked(tmp_path):
    t0 = time.monotonic()
    p = call(tmp_path, "2", "out")
    assert p.returncode == 0 and "still running" in p.stdout, p.stdout
    assert time.monotonic() - t0 < 20
    (tmp_path / "work" / "go").touch()  # let the chain end
