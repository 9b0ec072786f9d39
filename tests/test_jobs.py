"""Bulk generation jobs: a real LocalCluster of 2 processes, real SIGKILLs, real concurrent jobs.

The tiny preset (16', 32-pixel tiles) with a random-weight model stands in for the demo preset at
a tiny resolution; the reference arrays are seeds 0-2 generated one by one, in this process.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from skies import tiny_model_and_preset

import mmdl
from mmdl import products
from mmdl.bulk import cluster
from mmdl.bulk.jobs import run_job
from mmdl.bulk.log import read_log
from mmdl.catalog import records
from mmdl.cli import main
from mmdl.pipeline.lease import Heartbeat, Lease, LeaseLost, lease_path
from mmdl.store import group_path

SEEDS = [0, 1, 2]
REPO = Path(__file__).resolve().parents[1]
THREADS = max(1, cluster.host_cores() // 2)  # library threads of each of the 2 single-threaded workers


@pytest.fixture(scope="module")
def ctx(module_tmp):
    from dask.distributed import Client, LocalCluster

    base = module_tmp("jobs")
    model, preset = tiny_model_and_preset(base)
    ref = base / "reference"
    # one by one, no cluster, with the library threads each worker of the cluster below uses (ducc0's
    # thread count changes lensed Q/U at float32 rounding level in a few pixels)
    code = ("import sys\n"
            "from mmdl.pipeline.process import set_threads\n"
            "from mmdl.pipeline.run import generate\n"
            "set_threads(int(sys.argv[1]))\n"
            "for seed in map(int, sys.argv[5:]):\n"
            "    generate(seed, preset=sys.argv[2], root=sys.argv[3], model=sys.argv[4], progress=False)")
    subprocess.run([sys.executable, "-c", code, str(THREADS), str(preset), str(ref), str(model),
                    *map(str, SEEDS)], check=True, cwd=REPO)
    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as lc, \
            Client(lc, set_as_default=False) as client:
        yield {"base": base, "model": str(model), "preset": str(preset), "ref": ref, "client": client,
               "cluster": lc}


def _maps(root, seed):
    return {p.key: mmdl.open_product(seed, p.component, p.frequency, stokes=p.stokes, root=root).values
            for p in products.PRODUCTS}


def _assert_same(root, ref, seeds):
    for seed in seeds:
        a, b = _maps(ref, seed), _maps(root, seed)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"seed {seed} {key}")


def _assert_clean(root):
    """Nothing left in staging: no leases, no work directories, no half-written groups."""
    assert sorted(p.name for p in (root / "store" / "_staging").iterdir()) == []


def _job(ctx, root, seeds, **kw):
    return run_job(seeds, ctx["preset"], root, ctx["model"], ctx["client"], progress=False, **kw)


def _cli(ctx, root, seeds, *extra):
    return [sys.executable, "-m", "mmdl.cli", "generate", "--preset", ctx["preset"], "--model", ctx["model"],
            "--seeds", seeds, "--root", str(root), "--dashboard", "none", "--no-progress",
            "--threads", str(THREADS), *extra]


def test_three_seeds_on_a_local_cluster_equal_one_by_one(ctx, tmp_path):
    s = _job(ctx, tmp_path, SEEDS, log=tmp_path / "job.jsonl")
    assert s.count("committed") == 3 and not s.failed
    assert sorted(r["seed"] for r in records(tmp_path)) == SEEDS
    _assert_same(tmp_path, ctx["ref"], SEEDS)
    _assert_clean(tmp_path)
    log = read_log(tmp_path / "job.jsonl")
    assert [r["event"] for r in log] == ["start", "seed", "seed", "seed", "end"]
    for rec in log[1:4]:
        assert rec["status"] == "committed" and rec["seconds"] > 0 and rec["tiles"] == 25 * 50
        assert set(rec["stages"]) == {"kappa", "bands", "stitch", "corrections", "cmb", "products"}
        assert rec["stages"]["bands"]["tasks"] == 25  # one task per tile-row band
        assert all(0.05 < st["peak_rss_gb"] < 4 for st in rec["stages"].values())
    assert log[-1]["committed"] == 3 and log[-1]["tiles_per_second"] > 0
    # the same command again: everything skipped, nothing rewritten
    again = _job(ctx, tmp_path, SEEDS, log=False)
    assert again.count("skipped") == 3 and again.count("committed") == 0


def test_worker_killed_mid_seed_then_rerun(ctx, tmp_path):
    client, seeds = ctx["client"], [0, 1]
    out = {}
    job = threading.Thread(target=lambda: out.update(s=_job(ctx, tmp_path, seeds, log=tmp_path / "a.jsonl")))
    job.start()
    bands = tmp_path / "store" / "_staging" / "work-mmdl-00000" / "bands"
    deadline = time.time() + 60
    while not (bands.is_dir() and len(list(bands.glob("band_*.npz"))) >= 3):  # mid-way through the bands
        assert time.time() < deadline and job.is_alive(), "the job never reached the bands stage"
        time.sleep(0.02)
    victim = min(client.run(os.getpid).values())
    os.kill(victim, signal.SIGKILL)
    job.join(timeout=120)
    assert not job.is_alive()
    assert victim not in client.run(os.getpid).values()  # the nanny restarted the killed worker
    # rerun the same command: ends with all seeds committed (whatever the first run left)
    s = _job(ctx, tmp_path, seeds, log=tmp_path / "b.jsonl")
    assert not s.failed and s.count("committed") + s.count("skipped") == 2
    assert sorted(r["seed"] for r in records(tmp_path)) == seeds
    _assert_same(tmp_path, ctx["ref"], seeds)
    _assert_clean(tmp_path)


def test_job_killed_mid_seed_resumes_at_its_first_incomplete_stage(ctx, tmp_path):
    """SIGKILL of the job itself (walltime): stale lease (dead pid), stale work; the rerun resumes."""
    proc = subprocess.Popen(_cli(ctx, tmp_path, "0", "--workers", "1"), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    state = tmp_path / "store" / "_staging" / "work-mmdl-00000" / "state.json"
    deadline = time.time() + 90
    try:
        while True:
            assert time.time() < deadline and proc.poll() is None, "the job ended before it was killed"
            try:
                if "bands" in json.loads(state.read_text())["done"]:
                    break
            except (FileNotFoundError, json.JSONDecodeError):
                pass
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert lease_path(tmp_path, "mmdl", 0).is_file() and records(tmp_path) == []
    s = _job(ctx, tmp_path, [0], log=tmp_path / "rerun.jsonl")
    assert s.count("committed") == 1
    assert "kappa, bands" in s.results[0].note  # resumed: kappa and bands were done before
    _assert_same(tmp_path, ctx["ref"], [0])
    _assert_clean(tmp_path)


def test_sigterm_stops_a_job_cleanly(ctx, tmp_path):
    """SIGTERM (SLURM's walltime warning, scancel): tasks cancelled, lease released, work kept."""
    proc = subprocess.Popen(_cli(ctx, tmp_path, "0", "--workers", "1"), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    state = tmp_path / "store" / "_staging" / "work-mmdl-00000" / "state.json"
    deadline = time.time() + 90
    while not (state.is_file() and "kappa" in state.read_text()):
        assert time.time() < deadline and proc.poll() is None, "the job ended before it was stopped"
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 130 and "rerun the same command to continue" in err, err
    assert not lease_path(tmp_path, "mmdl", 0).exists() and state.is_file() and records(tmp_path) == []


def test_two_concurrent_jobs_on_overlapping_seeds_make_each_seed_once(ctx, tmp_path):
    logs = [tmp_path / "a.jsonl", tmp_path / "b.jsonl"]
    # opposite orders, so that both jobs reach the same seeds at the same time
    procs = [subprocess.Popen(_cli(ctx, tmp_path, seeds, "--workers", "1", "--log", str(log)), cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for seeds, log in (("0-1", logs[0]), ("1,0", logs[1]))]
    outs = [p.communicate(timeout=180)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    seed_recs = [r for log in logs for r in read_log(log) if r["event"] == "seed"]
    for seed in (0, 1):
        statuses = sorted(r["status"] for r in seed_recs if r["seed"] == seed)
        assert statuses == ["committed", "skipped"], (seed, statuses, outs)
    assert sorted(r["seed"] for r in records(tmp_path)) == [0, 1]
    assert sorted(p.name for p in (tmp_path / "store" / "mmdl").iterdir()) == ["00000", "00001"]
    _assert_same(tmp_path, ctx["ref"], [0, 1])
    _assert_clean(tmp_path)


def test_a_seed_that_keeps_failing_is_reported_and_the_others_go_on(ctx, tmp_path):
    blocker = group_path(tmp_path, "mmdl", 1, "car")  # something in the way of seed 1's commit
    blocker.parent.mkdir(parents=True)
    blocker.write_text("not a zarr group")
    s = _job(ctx, tmp_path, [0, 1], retries=0, log=tmp_path / "job.jsonl")
    assert s.failed == [1] and s.count("committed") == 1
    assert s.results[1].attempts == 2 and "FileExistsError" in s.results[1].error
    assert "seed 1 FAILED after 2 attempt(s)" in s.table()
    assert [r["seed"] for r in records(tmp_path)] == [0]
    _assert_same(tmp_path, ctx["ref"], [0])
    assert not lease_path(tmp_path, "mmdl", 1).exists()  # released: another job may try it
    log = {r["seed"]: r["status"] for r in read_log(tmp_path / "job.jsonl") if r["event"] == "seed"}
    assert log == {0: "committed", 1: "failed"}


def test_leases(tmp_path):
    a = Lease.acquire(tmp_path, "mmdl", 5, job="a", timeout=60)
    assert a is not None and Lease.acquire(tmp_path, "mmdl", 5, job="b", timeout=60) is None
    a.check()
    a.release()
    assert not a.path.exists()
    # holder on this host whose pid is dead: stale at once
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    path = lease_path(tmp_path, "mmdl", 6)
    path.write_text(json.dumps({"host": socket.gethostname(), "pid": dead.pid, "token": "x", "job": "dead"}))
    broke = []
    b = Lease.acquire(tmp_path, "mmdl", 6, job="b", timeout=60, log=broke.append)
    assert b is not None and "is dead" in broke[0]
    # holder on another host: alive while its heartbeat is fresh, stale once it is old
    path = lease_path(tmp_path, "mmdl", 7)
    path.write_text(json.dumps({"host": "elsewhere", "pid": 1, "token": "y", "job": "far"}))
    assert Lease.acquire(tmp_path, "mmdl", 7, timeout=60) is None
    os.utime(path, (time.time() - 120, time.time() - 120))
    c = Lease.acquire(tmp_path, "mmdl", 7, timeout=60)
    assert c is not None
    # the heartbeat keeps a lease fresh; a holder whose lease was taken over learns it
    os.utime(c.path, (time.time() - 50, time.time() - 50))
    with Heartbeat(interval=0.05) as beats:
        beats.add(7, c)
        time.sleep(0.3)
        assert time.time() - c.path.stat().st_mtime < 5
        os.utime(c.path, (time.time() - 120, time.time() - 120))
        d = Lease.acquire(tmp_path, "mmdl", 7, timeout=60)  # judged stale: taken over
        assert d is not None
        time.sleep(0.3)
        assert 7 in beats.lost
    with pytest.raises(LeaseLost):
        c.check()
    c.release()  # not ours any more: left alone
    assert d.token_on_disk() == d.token


def test_local_plan_and_worker_threads(ctx):
    p = cluster.local_plan(cores=16, memory=64e9)
    assert (p.workers, p.threads_per_worker, p.library_threads) == (16, 1, 1)
    p = cluster.local_plan(cores=16, memory=64e9, seed_memory=16e9)  # the paper preset's heaviest task
    assert (p.workers, p.library_threads) == (3, 5)
    p = cluster.local_plan(workers=2, threads_per_worker=2, cores=8, memory=64e9)
    assert (p.workers, p.library_threads) == (2, 2)
    threads = cluster.worker_threads(ctx["client"])
    cores = cluster.host_cores()
    assert len(threads) == 2 and set(threads.values()) == {max(1, cores // 2)} == {THREADS}


def test_slurm_job_script_has_the_requested_resources(ctx, tmp_path, capsys):
    pytest.importorskip("dask_jobqueue")
    opts = cluster.SlurmOptions(account="astro", partition="gpu", walltime="02:00:00", cores=8, memory="32GB",
                                gpus=1, processes=2)
    script = cluster.slurm_job_script(opts)
    for line in ("#SBATCH -A astro", "#SBATCH -p gpu", "#SBATCH -t 02:00:00", "#SBATCH --cpus-per-task=8",
                 "#SBATCH --mem=30G", "#SBATCH --gres=gpu:1", "export OMP_NUM_THREADS=4"):
        assert line in script, (line, script)
    assert "--nworkers 2" in script and "--nthreads 1" in script
    lifetime = int(script.split("--lifetime ")[1].split("s")[0])
    stagger = int(script.split("--lifetime-stagger ")[1].split("s")[0])
    assert lifetime + stagger < 2 * 3600  # workers retire before the walltime
    # the command line, options from a file overridden by flags
    cfg = tmp_path / "slurm.toml"
    cfg.write_text('[slurm]\naccount = "cosmo"\npartition = "cpu"\nwalltime = "1-00:00:00"\ncores = 32\n'
                   'memory = "128GB"\njob_extra = ["--constraint=haswell"]\n'
                   'prologue = ["module load python"]\n')
    rc = main(["generate", "--preset", ctx["preset"], "--seeds", "0-499", "--slurm-config", str(cfg),
               "--partition", "long", "--dry-run"])
    out = capsys.readouterr().out
    assert rc == 0
    for line in ("#SBATCH -A cosmo", "#SBATCH -p long", "#SBATCH -t 1-00:00:00", "#SBATCH --cpus-per-task=32",
                 "#SBATCH --constraint=haswell", "module load python"):
        assert line in out, (line, out)


def test_slurm_without_dask_jobqueue_says_how_to_install_it(ctx):
    code = ("import sys; sys.modules['dask_jobqueue'] = None\n"
            "from mmdl.cli import main\n"
            f"sys.exit(main(['generate', '--preset', {ctx['preset']!r}, '--seeds', '0-9', '--slurm', "
            "'--dry-run']))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60,
                         check=False)
    assert out.returncode == 2 and "pip install 'mmdl[hpc]'" in out.stderr, out.stderr


def test_scheduler_that_does_not_answer_fails_fast_with_its_address(ctx, tmp_path, capsys):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    with pytest.raises(cluster.ClusterError, match=f"tcp://127.0.0.1:{port}"):
        cluster.connect(f"tcp://127.0.0.1:{port}", timeout=2)
    assert time.perf_counter() - t0 < 10
    with socket.socket() as mute:  # accepts TCP connections, never speaks
        mute.bind(("127.0.0.1", 0))
        mute.listen(8)
        addr = f"tcp://127.0.0.1:{mute.getsockname()[1]}"
        t0 = time.perf_counter()
        rc = main(["generate", "--preset", ctx["preset"], "--model", ctx["model"], "--seeds", "0-2",
                   "--root", str(tmp_path), "--scheduler", addr, "--connect-timeout", "2", "--no-progress"])
        assert time.perf_counter() - t0 < 10
    err = capsys.readouterr().err
    assert rc == 2 and f"no dask scheduler answered at {addr}" in err, err
    assert records(tmp_path) == []


def test_scheduler_file_joins_an_existing_cluster(ctx, tmp_path):
    path = tmp_path / "scheduler.json"
    path.write_text(json.dumps({"address": ctx["cluster"].scheduler_address}))
    with cluster.open_client(str(path)) as (client, desc):
        assert len(client.scheduler_info(n_workers=-1)["workers"]) == 2
        assert ctx["cluster"].scheduler_address in desc
    with pytest.raises(cluster.ClusterError, match="neither a scheduler address"):
        cluster.connect(str(tmp_path / "missing.json"))
