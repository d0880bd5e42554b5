"""A Ray cluster of separate hosts (network namespaces on a bridge, `deploy/ray/netns_cluster.py`):
a head with token authentication, two simulated eight-GPU servers and a client host.

Every address is inside namespaces this module makes and removes; nothing listens on, or
sends to, any other address. Where namespaces cannot be made (no root), the tests skip
loudly, as the full-disk test does.
"""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from loud_skip import skip_loudly

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("netns_cluster", ROOT / "deploy" / "ray" / "netns_cluster.py")
netns_cluster = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(netns_cluster)

# The head declares a node dead after about 5 s without an answer (Ray's default is
# tens of seconds): the cut tests then take seconds, not minutes.
FAST_HEALTH_CHECK = {"RAY_health_check_period_ms": "1000", "RAY_health_check_timeout_ms": "1000",
                     "RAY_health_check_failure_threshold": "5"}


@pytest.fixture(scope="module")
def cluster():
    skip_loudly("CROSS-HOST TESTS", netns_cluster.NetnsCluster.available())
    # A short root: Ray's unix sockets live under each host's temp dir (a 107-byte limit).
    root = Path(tempfile.mkdtemp(prefix="grvtst-", dir="/tmp"))
    # The head's link is the relay of deploy/ray/link_delay.py (a veth where the kernel has
    # netem), so the slow-link test can delay it; unslowed it costs a step nothing measurable.
    relayed = () if netns_cluster.NetnsCluster.has_netem() else ("head",)
    c = netns_cluster.NetnsCluster(name="grvtst", root=root, env=FAST_HEALTH_CHECK, supervised=True,
                                   relayed=relayed)
    try:
        with c.running():  # also clears what an interrupted earlier session left
            yield c
    finally:
        shutil.rmtree(root, ignore_errors=True)


def test_the_cluster_joins_across_hosts_with_its_token(cluster):
    r = cluster.resources()
    assert r["nodes"] == [cluster.address(h) for h in ("head", "w1", "w2")]
    assert r["resources"]["GPU"] == 16.0  # two eight-GPU servers; the head offers none
    # A client without the token is refused.
    env = {k: v for k, v in cluster.env().items() if not k.startswith("RAY_AUTH_TOKEN")}
    code = f"import ray; ray.init(address='{cluster.head_address}', logging_level='ERROR')"
    refused = cluster.exec("client", [sys.executable, "-c", code], env=env, timeout=60)
    assert refused.returncode != 0 and "token" in refused.stderr.lower()
    # Nothing of the cluster is in the machine's own namespace: no link, no address.
    links = subprocess.run(["ip", "-o", "addr"], capture_output=True, text=True).stdout
    assert "grvtst" not in links and netns_cluster.SUBNET + "." not in links


def _alive(cluster) -> list[str]:
    return cluster.resources()["nodes"]


def supervise(cluster, host: str, supervised: bool = True) -> None:
    """``host``'s node started again under deploy/ray/supervise.py, as a server's supervisor
    runs it (its console: ``root/<host>-supervisor.log``), or, ``supervised=False``, as
    `netns_cluster.py up` starts it by default (plain `ray start --block`); nothing to do if it
    already runs so."""
    if (host in cluster.supervised) == supervised:
        return
    address = cluster.address(host)
    cluster.kill_host(host)
    wait_until(lambda: address not in _alive(cluster), 60, f"{host}'s killed node was never declared dead")
    cluster.start_worker(host, supervised=supervised)
    wait_until(lambda: address in _alive(cluster), 120, f"{host}'s node never joined")


def wait_until(done, timeout: float, what: str) -> float:
    """Polls ``done()`` each second; the seconds it took, or an AssertionError saying ``what``."""
    t0 = time.time()
    while not done():
        assert time.time() - t0 < timeout, what
        time.sleep(1)
    return time.time() - t0


def supervisor_console(cluster, host: str) -> list[str]:
    text = (cluster.root / f"{host}-supervisor.log").read_text(errors="replace")
    return [line for line in text.splitlines() if line.strip()]


def test_a_cut_server_is_declared_dead_and_its_supervised_node_starts_again_with_one_line(cluster):
    """w2's link cut until the head declares its node dead, then mended: the node finds it
    was declared dead and ends, and its supervisor says so in one line (the raylet's own
    output, with any stack dump, goes to the node's log) and starts it again; it joins."""
    w2 = cluster.address("w2")
    supervise(cluster, "w2")
    cluster.cut("w2")
    try:
        detect_s = wait_until(lambda: w2 not in _alive(cluster), 60, "the head never noticed the cut link")
    finally:
        cluster.mend("w2")
    rejoin_s = wait_until(lambda: w2 in _alive(cluster), 180, "the supervised node never joined again")
    assert cluster.resources()["resources"]["GPU"] == 16.0
    console = supervisor_console(cluster, "w2")
    ended = [line for line in console if "the node ended" in line]
    assert len(ended) == 1 and all("supervise:" in line for line in console), console
    assert not any("StackTrace" in line for line in console)
    node_log = (cluster.root / "w2-node.log").read_text(errors="replace")
    print(f"\ncut w2: declared dead after {detect_s:.1f} s; its supervised node joined again {rejoin_s:.1f} s after "
          f"the link came back; the console's one line: {ended[0]!r}; the node's log has "
          f"{node_log.count(chr(10))} lines{' with a stack dump' if 'StackTrace' in node_log else ''}")


def logged_step(log: Path, steps: int) -> int:
    """The last meta-step a job's log names (its plain ``meta-step N/M`` progress lines), 0 before any."""
    done = re.findall(rf"meta-step (\d+)/{steps}", log.read_text(errors="replace")) if log.exists() else []
    return max(map(int, done), default=0)


def wait_for_step(job, log: Path, steps: int, step: int, timeout: float) -> int:
    """Waits until the job submitted as ``job`` (its log ``log``) has logged ``step``; returns the step it logged."""
    deadline = time.time() + timeout
    while (at := logged_step(log, steps)) < step:
        assert job.poll() is None, log.read_text(errors="replace")[-3000:]
        assert time.time() < deadline, f"the run did not reach step {step}"
        time.sleep(2)
    return at


@pytest.mark.slow
def test_a_run_submitted_from_the_client_survives_a_cut_server(cluster):
    """`ray job submit` from the client host, as docs/cluster.md tells a user; one learner
    on each server; w2's link is cut for longer than the head's node timeout mid-run, then
    its node is started again. The run finishes, its learner on w2 replaced."""
    steps = 30
    home = cluster.root / "home"
    uri = f"sqlite:///{cluster.root / 'mlflow.db'}"
    env_json = '{"env_vars": {"GROOVE_HOME": "%s"}}' % home
    log = cluster.root / "job.log"
    job = cluster.popen("client", ["ray", "job", "submit", "--address", cluster.dashboard_url, "--working-dir",
                                   str(ROOT), "--runtime-env-json", env_json, "--", "groove", "train", "--preset",
                                   "smoke", "--address", "auto", "--num-learners", "2", "-o", f"max_steps={steps}",
                                   "-o", "metatest_every=0", "-o", "checkpoint_every=5", "--tracking-uri", uri],
                        log="job", cwd=str(ROOT))
    wait_for_step(job, log, steps, 8, timeout=400)
    cluster.cut("w2")
    time.sleep(25)  # past the head's node timeout (about 12 s here)
    cluster.mend("w2")
    cluster.kill_host("w2")
    cluster.start_worker("w2", supervised=True)
    client, run = finished_run(job, log, uri, timeout=600)
    replaced = client.get_metric_history(run.info.run_id, "fault/learners_replaced")
    assert max(m.value for m in replaced) >= 1
    assert max(m.step for m in client.get_metric_history(run.info.run_id, "meta/grad_norm")) >= steps - 10


@pytest.mark.slow
def test_a_run_across_a_slow_head_link_finishes_with_every_step_once(cluster):
    """The head's link (the driver's, and the coordinator's) at 20 ms more each round trip
    and 1 Gbit/s, all run long: `ray job submit` from the client, one learner on each
    server. Nothing is lost or repeated. What the delay costs a step is the benchmark's
    (`benchmarks/netns_links.py --slow-link 20`); here the figures are only written out."""
    steps, home = 12, cluster.root / "home-slow"
    uri = f"sqlite:///{cluster.root / 'slow.db'}"
    cluster.slow("head", 20, "1gbit")
    try:
        job = cluster.popen("client", [
            "ray", "job", "submit", "--address", cluster.dashboard_url, "--working-dir", str(ROOT),
            "--runtime-env-json", json.dumps({"env_vars": {"GROOVE_HOME": str(home)}}), "--", "groove", "train",
            "--preset", "smoke", "--address", "auto", "--num-learners", "2", "-o", f"max_steps={steps}",
            "-o", "metatest_every=0", "-o", "checkpoint_every=4", "--tracking-uri", uri], log="slow-job",
            cwd=str(ROOT))
        client, run = finished_run(job, cluster.root / "slow-job.log", uri, timeout=900)
    finally:
        cluster.unslow("head")
    history = {key: client.get_metric_history(run.info.run_id, key) for key in ("meta/skipped", "time/gather_s")}
    assert sorted(m.step for m in history["meta/skipped"]) == list(range(1, steps + 1))  # each step once
    assert sum(m.value for m in history["meta/skipped"]) == 0
    gathers = sorted(m.value for m in history["time/gather_s"])
    # The learners' answers cross the head's link, so no gather can beat one round trip.
    assert gathers[0] >= 0.020
    print(json.dumps({"test": "slow_head_link", "steps": steps, "gather_s_median": gathers[len(gathers) // 2],
                      "gather_s_min": gathers[0]}))


def finished_run(job, log: Path, uri: str, timeout: float):
    """``(client, run)`` of the one run in the store at ``uri`` once the submitted ``job``
    (its log ``log``) has succeeded with no traceback, and the run is FINISHED."""
    from mlflow import MlflowClient

    assert job.wait(timeout=timeout) == 0, log.read_text(errors="replace")[-3000:]
    text = log.read_text(errors="replace")
    assert "Traceback" not in text and "succeeded" in text
    client = MlflowClient(uri)
    (run,) = client.search_runs([e.experiment_id for e in client.search_experiments()], max_results=5)
    assert run.info.status == "FINISHED"
    return client, run


def _ray_job(cluster, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``ray job ARGS`` from the client host, against the head's dashboard."""
    verb, *rest = args
    return cluster.exec("client", ["ray", "job", verb, "--address", cluster.dashboard_url, *rest], timeout=timeout)


def _submit(cluster, home: Path, *train_args: str) -> str:
    """`groove train TRAIN_ARGS` submitted from the client without waiting; the job's id."""
    env_json = json.dumps({"env_vars": {"GROOVE_HOME": str(home)}})
    r = _ray_job(cluster, "submit", "--no-wait", "--working-dir", str(ROOT), "--runtime-env-json", env_json,
                 "--", "groove", "train", *train_args, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return re.search(r"raysubmit_\w+", r.stdout + r.stderr).group(0)


def _wait_job(cluster, job_id: str, timeout: float) -> str:
    """The job's final status (SUCCEEDED, FAILED, STOPPED), polled from the client host."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        r = _ray_job(cluster, "status", job_id)
        found = re.search(r"\b(succeeded|failed|stopped)\b", r.stdout + r.stderr, re.IGNORECASE)
        if found:
            return found.group(1).upper()
        time.sleep(5)
    raise AssertionError(f"job {job_id} did not end within {timeout:.0f} s")


def _metric_steps(uri: str, experiment: str, key: str = "meta/skipped") -> tuple[str, list[int]]:
    """The run's status and the steps of ``key`` (meta/skipped: logged at every step, also one
    in which no learner answered and so no meta/loss exists)."""
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id]) if exp else []
    if not runs:
        return "", []
    (run,) = runs
    return run.info.status, [m.step for m in client.get_metric_history(run.info.run_id, key)]


@pytest.mark.slow
def test_the_drivers_host_cut_off_past_rays_timeouts_then_resume_latest_continues_it(cluster):
    """The head's link down (a submitted job's driver runs on the head) for 75 s: past the
    head's node timeout (about 12 s here) and the workers' GCS reconnect timeout (Ray's
    60 s), so both servers' nodes are lost to the run. Then the link comes back and a
    supervisor starts the servers' nodes again. The job ends or goes on as docs/cluster.md
    says; where it ended, `groove train --resume latest` continues it from its last
    checkpoint. Either way the run ends FINISHED with every meta-step logged once."""
    steps, experiment = 150, "driver-cut"  # long enough to be mid-run when the link goes (about 1 step/s)
    home = cluster.root / "home-driver-cut"
    uri = f"sqlite:///{cluster.root / 'driver-cut.db'}"
    common = ["--preset", "smoke", "--address", "auto", "--num-learners", "2", "--experiment", experiment,
              "--tracking-uri", uri, "-o", f"max_steps={steps}", "-o", "metatest_every=0", "-o", "checkpoint_every=5"]
    job = _submit(cluster, home, *common)
    deadline = time.time() + 600
    # Read from the job's log, not the store: opening the sqlite store while the job
    # creates it races the job's own table creation.
    while max(map(int, re.findall(rf"meta-step (\d+)/{steps}", _ray_job(cluster, "logs", job).stdout)), default=0) < 8:
        assert time.time() < deadline, "the run did not reach step 8"
        time.sleep(5)
    cluster.cut("head")
    t_cut = time.time()
    time.sleep(75)
    cluster.mend("head")
    at_mend = max(_metric_steps(uri, experiment)[1], default=0)
    for host in cluster.workers:  # as a supervisor would: the servers' nodes started again
        cluster.kill_host(host)
    time.sleep(1)
    for host in cluster.workers:
        cluster.start_worker(host, supervised=True)
    cluster.wait_for(3)
    whole_s = time.time() - t_cut
    status = _wait_job(cluster, job, timeout=900)
    resumed = None
    if status != "SUCCEEDED":
        resumed = _submit(cluster, home, *_resume_latest(experiment, uri))
        ended = _wait_job(cluster, resumed, timeout=900)
        assert ended == "SUCCEEDED", _ray_job(cluster, "logs", resumed).stdout[-3000:]
    run_status, logged = _metric_steps(uri, experiment)
    assert run_status == "FINISHED"
    assert sorted(logged) == list(range(1, steps + 1))  # every step once: nothing lost, nothing twice
    without_learners = sorted(set(range(1, steps + 1)) - set(_metric_steps(uri, experiment, "meta/loss")[1]))
    logs = _ray_job(cluster, "logs", resumed or job).stdout
    assert "Traceback" not in logs
    how = ""
    if resumed:
        found = re.search(r"resumed at meta-step \d+", logs)
        how = f"; `--resume latest` continued it ({found.group(0) if found else 'no resume line'})"
    print(f"\nhead cut for 75 s, the run at step {at_mend} when it came back: the first job {status}{how}; "
          f"the servers' nodes were back {whole_s:.0f} s after the cut; all {steps} steps logged once, "
          f"steps {without_learners} with no learner answering (skipped)")


def _resume_latest(experiment: str, uri: str) -> list[str]:
    """`groove train`'s arguments that continue the experiment's newest run (its own config)."""
    return ["--resume", "latest", "--address", "auto", "--experiment", experiment, "--tracking-uri", uri]


@pytest.mark.slow
def test_the_head_lost_mid_run_then_resume_latest_continues_it_exactly(cluster):
    """Every process of the head's host killed mid-run (its GCS and the job's driver with
    it), as a crashed head machine would: the job cannot go on. The cluster is started
    again and `groove train --resume latest` is submitted from the client, as
    docs/cluster.md says: it continues from the last checkpoint into the same MLflow run,
    logs every meta-step once, and ends in the state of an uninterrupted run (the Ray run
    equals the single-process one up to the float error of averaging)."""
    import jax
    import numpy as np

    from groove_core.metatrain import trainer_for
    from services.checkpoints import Checkpointer
    from services.config import job as config

    steps, experiment = 150, "head-lost"  # about 1 step/s: mid-run when the head goes
    home = cluster.root / "home-head-lost"
    uri = f"sqlite:///{cluster.root / 'head-lost.db'}"
    job = _submit(cluster, home, "--preset", "smoke", "--address", "auto", "--num-learners", "2",
                  "--experiment", experiment, "--tracking-uri", uri, "-o", f"max_steps={steps}",
                  "-o", "metatest_every=0", "-o", "checkpoint_every=5")
    wait_until(lambda: max(map(int, re.findall(rf"meta-step (\d+)/{steps}", _ray_job(cluster, "logs", job).stdout)),
                           default=0) >= 12, 900, "the run did not reach step 12")
    for host in ("head", *cluster.workers):  # the head machine crashed; its servers' nodes go with it
        cluster.kill_host(host)
    (cluster.root / "ray-head" / "ray_current_cluster").unlink(missing_ok=True)
    cluster.start_head()
    cluster.wait_for(1)
    for host in cluster.workers:
        cluster.start_worker(host, supervised=True)
    cluster.wait_for(3)
    resumed = _submit(cluster, home, *_resume_latest(experiment, uri))
    ended = _wait_job(cluster, resumed, timeout=900)
    logs = _ray_job(cluster, "logs", resumed).stdout
    assert ended == "SUCCEEDED" and "Traceback" not in logs, logs[-3000:]
    at = int(re.search(r"resumed at meta-step (\d+)", logs).group(1))
    assert 10 <= at < steps and at % 5 == 0  # the last checkpoint before the crash
    run_status, logged = _metric_steps(uri, experiment, "meta/loss")
    assert run_status == "FINISHED" and sorted(logged) == list(range(1, steps + 1))  # each step once
    # The final state against an uninterrupted single-process run of the same config.
    job_cfg = config.resolve("smoke", overrides=["num_learners=2"])
    trainer = trainer_for(job_cfg.global_core())
    (run_dir,) = (home / "checkpoints").iterdir()
    got = Checkpointer(run_dir).restore(trainer.abstract_state())
    want = trainer.init()
    for _ in range(steps):
        want, _ = trainer.step(want)
    assert got.step == steps
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(want)[0], jax.tree.leaves(got.state)):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6, err_msg=jax.tree_util.keystr(path))
        else:
            assert np.array_equal(x, y), jax.tree_util.keystr(path)
    print(f"\nhead lost after step 12 or later; `--resume latest` continued at meta-step {at}; all {steps} steps "
          "logged once; the final state equals an uninterrupted run's")


@pytest.fixture(scope="module")
def tracked_cluster():
    """The same recipe with a fifth host, ``mlflow``: PostgreSQL and an MLflow tracking
    server on it (served artifacts), as deploy/mlflow configures them."""
    skip_loudly("CROSS-HOST TRACKING TESTS", netns_cluster.NetnsCluster.available() or (
        None if netns_cluster.NetnsCluster.postgres_bin() else "PostgreSQL's server is not installed"))
    root = Path(tempfile.mkdtemp(prefix="grvtk-", dir="/tmp"))
    c = netns_cluster.NetnsCluster(name="grvtk", root=root, env=FAST_HEALTH_CHECK, tracking=True)
    try:
        with c.running(lambda: (c.up(), c.start_tracking())):
            yield c
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _store(cluster, code: str) -> dict:
    """Ask the tracking server something from the client host (the only way in): ``code``
    sets ``out`` from ``client``, an MlflowClient of the server; returns ``out``."""
    script = ("import json, warnings; warnings.simplefilter('ignore'); from mlflow import MlflowClient; "
              f"client = MlflowClient({cluster.tracking_uri!r}); out = {{}}\n{code}\nprint('OUT', json.dumps(out))")
    r = cluster.exec("client", [sys.executable, "-c", script], timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    (line,) = [x for x in r.stdout.splitlines() if x.startswith("OUT ")]
    return json.loads(line.removeprefix("OUT "))


@pytest.mark.slow
def test_sixteen_learners_on_two_servers_with_paper_eta_report_to_postgres(tracked_cluster):
    """Section 2 of the cluster recipe: 16 learners (8 on each simulated eight-GPU server,
    one GPU each), small shapes but the paper's η (LSTM 256: a 1.09 MB meta-gradient),
    60 meta-steps, submitted from the client host; its metrics and η land in the
    PostgreSQL-backed MLflow, its model is registered there, and every step says the bytes
    the coordinator received and sent and the seconds it spent gathering."""
    c, steps, learners = tracked_cluster, 60, 16
    env_json = json.dumps({"env_vars": {"GROOVE_HOME": str(c.root / "home")}})
    job = c.popen("client", ["ray", "job", "submit", "--address", c.dashboard_url, "--working-dir", str(ROOT),
                             "--runtime-env-json", env_json, "--", "groove", "train", "--preset", "smoke",
                             "--address", "auto", "--num-learners", str(learners), "--tracking-uri", c.tracking_uri,
                             "--experiment", "cross-host", "-o", f"num_lifetimes={learners}",
                             "-o", "lifetimes_per_learner=1", "-o", "lpg.hidden=256", "-o", "lpg.cell=lstm",
                             "-o", f"max_steps={steps}", "-o", "metatest_every=0", "-o", "checkpoint_every=20",
                             "-o", "top_levels=0"], log="job16", cwd=str(ROOT))
    t0 = time.time()
    assert job.wait(timeout=3000) == 0, (c.root / "job16.log").read_text(errors="replace")[-3000:]
    wall = time.time() - t0
    text = (c.root / "job16.log").read_text(errors="replace")
    assert "Traceback" not in text and "succeeded" in text
    got = _store(c, """
(run,) = client.search_runs([client.get_experiment_by_name("cross-host").experiment_id])
out["status"] = run.info.status
out["tags"] = run.data.tags
for key in ("meta/loss", "coordinator/bytes_received", "coordinator/eta_bytes_sent", "time/gather_s", "time/step_s",
            "fault/learners_answered"):
    out[key] = {m.step: m.value for m in client.get_metric_history(run.info.run_id, key)}
mv = client.get_model_version_by_alias("groove-eta", "last")
out["model"] = {"run_id": mv.run_id, "version": mv.version, "description": mv.description, "id": run.info.run_id}
out["artifacts"] = [a.path for a in client.list_artifacts(run.info.run_id)]
""")
    assert got["status"] == "FINISHED"
    assert sorted(int(s) for s in got["meta/loss"]) == list(range(1, steps + 1))
    assert set(got["fault/learners_answered"].values()) == {learners}
    assert got["tags"]["groove.learner_devices"].startswith(f"{learners} learner")
    assert got["model"]["run_id"] == got["model"]["id"] and f"meta-step {steps}" in got["model"]["description"]
    assert "config.yaml" in got["artifacts"]  # served by the tracking host, from its own disk
    received = sorted(got["coordinator/bytes_received"].values())
    eta_bytes = sorted(got["coordinator/eta_bytes_sent"].values())[0]
    assert 1.0e6 < eta_bytes < 1.2e6  # the paper's η
    assert received[0] >= learners * eta_bytes  # every learner's summed gradient, each the size of η
    gather = sorted(got["time/gather_s"].values())
    step_s = sorted(got["time/step_s"].values())
    figures = {"learners": learners, "steps": steps, "eta_bytes": eta_bytes,
               "received_bytes_median": received[len(received) // 2],
               "gather_s_median": gather[len(gather) // 2], "step_s_median": step_s[len(step_s) // 2],
               "job_wall_s": round(wall, 1), "learner_devices": got["tags"]["groove.learner_devices"]}
    print("\nFIGURES " + json.dumps(figures))


@pytest.mark.slow
def test_the_tracking_server_cut_off_for_a_minute_loses_nothing_and_repeats_nothing(tracked_cluster):
    """The tracking host's link down for 60 s in the middle of a run submitted from the
    client: the run goes on (its metrics spooled on the driver's disk and sent when the
    link is back), and the store ends with every step's metrics once."""
    c, steps = tracked_cluster, 40
    env_json = json.dumps({"env_vars": {"GROOVE_HOME": str(c.root / "home-cut")}})
    log = c.root / "jobcut.log"
    job = c.popen("client", ["ray", "job", "submit", "--address", c.dashboard_url, "--working-dir", str(ROOT),
                             "--runtime-env-json", env_json, "--", "groove", "train", "--preset", "smoke",
                             "--address", "auto", "--num-learners", "2", "--tracking-uri", c.tracking_uri,
                             "--experiment", "tracking-cut", "-o", f"max_steps={steps}", "-o", "metatest_every=0",
                             "-o", "checkpoint_every=10", "-o", "tracking_wait_s=300"], log="jobcut", cwd=str(ROOT))
    at = wait_for_step(job, log, steps, 8, timeout=600)
    c.cut("mlflow")
    time.sleep(60)
    during = logged_step(log, steps)
    c.mend("mlflow")
    assert job.wait(timeout=900) == 0, log.read_text(errors="replace")[-3000:]
    assert during > at  # training went on while the store was away
    got = _store(c, """
(run,) = client.search_runs([client.get_experiment_by_name("tracking-cut").experiment_id])
out["status"] = run.info.status
out["steps"] = [m.step for m in client.get_metric_history(run.info.run_id, "meta/loss")]
""")
    assert got["status"] == "FINISHED"
    assert sorted(got["steps"]) == list(range(1, steps + 1))  # every step once: nothing lost, nothing twice
    print(f"\ntracking host cut for 60 s from step {at}: the run reached step {during} meanwhile; "
          f"all {steps} steps in the store once")


@pytest.mark.slow
def test_sixteen_learners_a_server_cut_off_are_held_and_move_back_when_its_node_starts_again(cluster):
    """16 learners, 8 on each server (one declared GPU each), w2's node under its supervisor.
    w2's link is cut for 30 s mid-run, past the head's node timeout: its node is declared
    dead and its eight learners are lost. w1 has no GPU free, so their replacements are held
    (their rows fresh on holders, not stepped) and the run goes on with w1's eight, counting
    the lost rows. The link comes back; w2's node ends (declared dead), its supervisor says so
    in one line and starts it again, and the eight move onto it with their rows: the run is
    whole, 16 learners, each on its own GPU again. Prints the steps and seconds to detect the
    loss and to be whole."""
    learners, steps, cut_s = 16, 60, 30
    supervise(cluster, "w2")
    uri = f"sqlite:///{cluster.root / 'mlflow16.db'}"
    env_json = json.dumps({"env_vars": {"GROOVE_HOME": str(cluster.root / "home16")}})
    log = cluster.root / "job16cut.log"
    job = cluster.popen("client", [
        "ray", "job", "submit", "--address", cluster.dashboard_url, "--working-dir", str(ROOT),
        "--runtime-env-json", env_json, "--", "groove", "train", "--preset", "smoke", "--address", "auto",
        "--num-learners", str(learners), "--tracking-uri", uri, "-o", f"num_lifetimes={learners}",
        "-o", "lifetimes_per_learner=1", "-o", f"max_steps={steps}", "-o", "metatest_every=0",
        "-o", "checkpoint_every=20", "-o", "top_levels=0"], log="job16cut", cwd=str(ROOT))
    cut_step = wait_for_step(job, log, steps, 10, timeout=2400)
    cut_at = time.time()
    cluster.cut("w2")
    time.sleep(cut_s)
    cluster.mend("w2")
    mended_at = time.time()
    client, run = finished_run(job, log, uri, timeout=1800)
    series = {k: {m.step: (m.value, m.timestamp / 1000) for m in client.get_metric_history(run.info.run_id, k)}
              for k in ("meta/loss", "fault/learners_answered", "fault/learners_held", "fault/learners_rejoined",
                        "fault/lost_lifetimes")}
    answered = {s: v for s, (v, _) in series["fault/learners_answered"].items()}
    assert sorted(series["meta/loss"]) == list(range(1, steps + 1))
    assert max(v for v, _ in series["fault/learners_held"].values()) == learners // 2
    short = [s for s, v in answered.items() if v < learners]
    assert short and min(answered.values()) == learners // 2  # the run went on with w1's eight
    whole = max(short) + 1
    assert whole <= steps and all(answered[s] == learners for s in range(whole, steps + 1))
    assert series["fault/learners_held"][steps][0] == 0 and series["fault/learners_rejoined"][steps][0] >= 8
    assert sum(v for v, _ in series["fault/lost_lifetimes"].values()) >= learners // 2  # w2's rows, counted
    console = supervisor_console(cluster, "w2")
    assert len([line for line in console if "the node ended" in line]) == 1
    assert not any("StackTrace" in line for line in console)
    ts = {s: t for s, (_, t) in series["meta/loss"].items()}
    held = min(s for s, (v, _) in series["fault/learners_held"].items() if v > 0)
    figures = {"learners": learners, "steps": steps, "cut_s": cut_s, "cut_after_step": cut_step,
               "held_at_step": held, "seconds_from_cut_to_held_step": round(ts[held] - cut_at, 1),
               "whole_at_step": whole, "seconds_from_mend_to_whole_step": round(ts[whole] - mended_at, 1),
               "steps_short": len(short), "lost_lifetimes": sum(v for v, _ in series["fault/lost_lifetimes"].values()),
               "supervisor_line": next(line for line in console if "the node ended" in line)}
    print("\nFIGURES " + json.dumps(figures))


@pytest.mark.slow
def test_the_documented_node_loss_recipe_finishes_and_says_each_event_in_one_line(cluster):
    """docs/cluster.md §7 as a user follows it (it hung before): w2's node unsupervised, `ray job
    submit ... groove train --preset smoke --address auto --num-learners 2 --max-steps 60` from
    the client, w2 cut at about step 20 and mended 40 s later. The run finishes with every step
    once, w2's learner replaced (held, with one line saying so, where no node has room for its
    whole request); its log says the node's loss in one line and holds no stack trace. Prints
    the figures docs/cluster.md quotes."""
    steps = 60
    supervise(cluster, "w2", supervised=False)
    try:
        uri = f"sqlite:///{cluster.root / 'recipe.db'}"
        env_json = json.dumps({"env_vars": {"GROOVE_HOME": str(cluster.root / "home-recipe")}})
        log = cluster.root / "recipe-job.log"
        job = cluster.popen("client", [
            "ray", "job", "submit", "--address", cluster.dashboard_url, "--working-dir", str(ROOT),
            "--runtime-env-json", env_json, "--", "groove", "train", "--preset", "smoke", "--address", "auto",
            "--num-learners", "2", "--max-steps", str(steps), "--tracking-uri", uri], log="recipe-job", cwd=str(ROOT))
        cut_step = wait_for_step(job, log, steps, 20, timeout=900)
        cut_at = time.time()
        cluster.cut("w2")
        time.sleep(40)
        cluster.mend("w2")
        client, run = finished_run(job, log, uri, timeout=1500)
        done_at = time.time()
        text = log.read_text(errors="replace")
        assert "StackTrace" not in text and "*** " not in text, text[-3000:]
        dead = [ln for ln in text.splitlines() if re.search(r"groove: Ray: node \S+ \(id \w+\) was marked dead", ln)]
        held = [ln for ln in text.splitlines() if "is replaced by a holder" in ln]
        # the node's loss in one line; the replacement held (and said so once) where no node had
        # room for its whole request, or placed where one had (CPU learners: JAX here has no CUDA)
        assert len(dead) == 1 and len(held) <= 1, text[-3000:]
        skipped = client.get_metric_history(run.info.run_id, "meta/skipped")
        assert sorted(m.step for m in skipped) == list(range(1, steps + 1))  # every step, once
        replaced = client.get_metric_history(run.info.run_id, "fault/learners_replaced")
        assert max(m.value for m in replaced) >= 1
        on_hold = {m.step: m.value for m in client.get_metric_history(run.info.run_id, "fault/learners_held")}
        first_replaced = min(m.step for m in replaced if m.value >= 1)
        print("\nFIGURES " + json.dumps({"test": "recipe", "steps": steps, "cut_after_step": cut_step,
                                         "replaced_at_step": first_replaced, "held_steps": sum(v > 0 for v in on_hold.values()),
                                         "seconds_cut_to_end": round(done_at - cut_at, 1), "dead_line": dead[0][:200],
                                         "held_line": held[0][:300] if held else None}))
    finally:
        supervise(cluster, "w2")  # as the other tests expect it


@pytest.mark.slow
def test_a_campaign_trains_on_both_servers_at_once_through_a_cut_link(cluster):
    """`groove campaign run --address` from the client host: the smoke campaign (2 arms × 2
    seeds), each server declaring one run unit, so two runs train at once, one per host. w1's
    link is cut past the head's node timeout while a run trains there, then its node starts
    again. The campaign ends with every run trained and scored, one MLflow run each, FINISHED
    (the interrupted one resumed into its own run), and the deviation reported."""
    from mlflow import MlflowClient

    work = cluster.root / "campaign"
    subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(work / "repo")], check=True)
    env = cluster.env(GROOVE_HOME=str(work / "home"), MLFLOW_DISABLE_TELEMETRY="true")
    plan = "tests/services/campaign/smoke_plan.yaml"
    cli = [sys.executable, "-m", "services.cli", "campaign"]
    reg = cluster.exec("client", [*cli, "register", plan], cwd=work / "repo", env=env, timeout=120)
    assert reg.returncode == 0, reg.stderr
    driver = cluster.popen("client", [*cli, "run", "smoke-campaign", "--address", cluster.dashboard_url,
                                      "--poll-s", "2"], log="campaign", cwd=work / "repo", env=env)
    runs = work / "home" / "campaigns" / "smoke-campaign" / "runs"

    def training_now() -> list[str]:
        out = []
        for f in runs.glob("*/attempts.json"):
            last = json.loads(f.read_text())[-1]
            if last["kind"] in ("train", "resume") and "ended" not in last:
                out.append(f.parent.name)
        return out

    wait_until(lambda: len(training_now()) == 2, 600, "two runs training at once")
    time.sleep(20)  # into their steps
    cluster.cut("w1")
    time.sleep(25)  # past the head's node timeout
    cluster.mend("w1")
    cluster.kill_host("w1")
    cluster.start_worker("w1", supervised=True)
    assert driver.wait(timeout=2400) == 0, (cluster.root / "campaign.log").read_text()[-3000:]
    attempts = {f.parent.name: json.loads(f.read_text()) for f in runs.glob("*/attempts.json")}
    assert sorted(attempts) == ["groove-0", "groove-1", "lpg-0", "lpg-1"]
    nodes = {a.get("driver_node") for tries in attempts.values() for a in tries if a["kind"] != "score"}
    assert len(nodes - {None}) == 2  # runs trained on both servers
    client = MlflowClient(f"sqlite:///{work / 'home' / 'mlflow.db'}")
    exp = client.get_experiment_by_name("campaign-smoke-campaign")
    children = client.search_runs([exp.experiment_id], "tags.campaign = 'smoke-campaign'")
    assert sorted(r.data.tags["mlflow.runName"] for r in children) == ["groove-0", "groove-1", "lpg-0", "lpg-1"]
    assert all(r.info.status == "FINISHED" for r in children)
    assert any(a["kind"] == "resume" for tries in attempts.values() for a in tries)  # the cut run went on
    rep = cluster.exec("client", [*cli, "report", "smoke-campaign"], cwd=work / "repo", env=env, timeout=300)
    assert rep.returncode == 0, rep.stderr
    report = json.loads((work / "home" / "campaigns" / "smoke-campaign" / "report.json").read_text())
    assert any(d["kind"] in ("resumed", "retried") for d in report["deviations"])
    print(json.dumps({"test": "campaign_across_hosts", "attempts": {k: [a["kind"] + ":" + a.get("status", "?")
                                                                       for a in v] for k, v in attempts.items()}}))
