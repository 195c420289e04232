"""``tools/gpu_pipeline.sh`` on this CPU with tiny chains: a chain is known by its command line
(another one in the same folder starts anew once the first finished, is refused while it
runs; RESTART=1 runs a finished one again), a restart keeps what the chain compiled, and a
folder inside the snapshotted tree is refused. The start / watch / status path itself is in
tests/test_gpu_r50k_script.py."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "tools", "gpu_pipeline.sh")


def call(tmp_path, chain: str, wait_s: str = "20", folder: str | None = None, **env: str):  # noqa: ANN201
    e = dict(os.environ, POLL_S="1", SITE=str(tmp_path / "no_site"), CACHE=str(tmp_path / "cache"),
             PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"], **env)
    return subprocess.run(["bash", SCRIPT, folder or str(tmp_path / "p"), wait_s, chain], cwd=ROOT, env=e,
                          capture_output=True, text=True, timeout=120)


def test_a_chain_is_known_by_its_command_line(tmp_path):
    p = call(tmp_path, "echo one > $P/../one.txt; exit 4")
    assert p.returncode == 4 and "finished rc=4" in p.stdout, p.stdout
    p = call(tmp_path, "echo one > $P/../one.txt; exit 4")  # the same: its status, not run again
    assert p.returncode == 4 and "finished in an earlier call (rc=4)" in p.stdout, p.stdout
    p = call(tmp_path, "echo one > $P/../one.txt; exit 4", RESTART="1")
    assert p.returncode == 4 and "RESTART=1 (it finished with rc=4): starting this chain" in p.stdout, p.stdout
    gate = tmp_path / "go"
    long_chain = f"while [ ! -e {gate} ]; do sleep 0.1; done; exit 0"
    p = call(tmp_path, long_chain, wait_s="1")  # another chain: starts anew, still running
    assert p.returncode == 0 and "another chain finished here (rc=4): starting this chain" in p.stdout, p.stdout
    assert "still running" in p.stdout, p.stdout
    p = call(tmp_path, "exit 0")  # a third one while the second runs: refused, the second goes on
    assert p.returncode == 2 and "refusing to start: exit 0" in p.stdout, p.stdout
    gate.touch()
    p = call(tmp_path, long_chain)
    assert p.returncode == 0 and "finished rc=0" in p.stdout, p.stdout


def test_a_restarted_chain_keeps_its_compile_cache(tmp_path):
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "seed_entry").write_text("from the machine's cache")
    chain = 'echo compiled > "$JAX_COMPILATION_CACHE_DIR/run_entry"; exit 0'
    p = call(tmp_path, chain)
    assert p.returncode == 0, p.stdout
    cache = tmp_path / "p" / "jaxcache"
    assert sorted(os.listdir(cache)) == ["run_entry", "seed_entry"]
    p = call(tmp_path, "exit 0")  # another chain: a fresh snapshot, the cache carried over
    assert p.returncode == 0 and "starting this chain" in p.stdout, p.stdout
    assert sorted(os.listdir(cache)) == ["run_entry", "seed_entry"]
    assert not (tmp_path / "p.jaxcache.keep").exists()


def test_a_folder_inside_the_tree_is_refused(tmp_path):
    p = call(tmp_path, "exit 0", folder=os.path.join(ROOT, "outputs", "pipeline_x"))
    assert p.returncode == 2 and "is inside the tree it snapshots" in p.stdout, p.stdout
    assert not os.path.exists(os.path.join(ROOT, "outputs", "pipeline_x"))
