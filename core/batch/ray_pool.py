"""The batch on a Ray cluster (optional: ``pip install ray==2.60.0``). Each task runs the same
per-object process as a local batch (runner.ObjectRun) on whichever node Ray picks, then
either leaves the folder on shared storage (the node sees this batch's OUT: same batch id in
batch.json) or sends it back as a tar archive that the driver unpacks into OUT. Every node
needs this package and the bpy module installed in the Python its Ray workers run.
"""
from __future__ import annotations

import io
import json
import os
from pathlib import Path
import shutil
import socket
import tarfile
import tempfile

from .inputs import BatchInputError, MANIFEST
from .runner import FAULT_ENV, MARKER, ObjectRun, Outcome

PIN = "ray==2.60.0"
# a returned folder is the whole scan folder (checkpoint included, as metrics.json lists it) but the job files
NOT_RETURNED = (".job.json", ".result.json", MARKER)


def check_address(address: str, timeout: float = 5.0) -> None:
    """BatchInputError unless something listens at a Ray ``HOST:PORT`` (ray.init would retry for minutes)."""
    if address == "local" or address == "auto":
        return
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise BatchInputError(f"--ray {address!r}: give the cluster's HOST:PORT (as 'ray start --head' prints it) "
                              f"or 'local'")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout).close()
    except OSError as e:
        raise BatchInputError(f"cannot reach the Ray cluster at {address} ({e.strerror or e}); start one with "
                              f"'ray start --head' or pass --ray local") from None


def _sees_batch(out: str, batch_id: str) -> bool:
    try:
        return json.loads((Path(out) / MANIFEST).read_text()).get("id") == batch_id
    except (OSError, ValueError):
        return False


def _pack(folder: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=3) as tar:
        for p in sorted(folder.iterdir()):
            if p.name not in NOT_RETURNED:
                tar.add(p, arcname=p.name)
    return buf.getvalue()


def object_task(job: dict, settings: dict) -> dict:
    """Runs on a Ray worker: one object, in its own process, as on a local batch."""
    transfer = settings["transfer"]
    shared = transfer == "shared" or (transfer == "auto" and _sees_batch(job["batch_out"], job["batch_id"]))
    if transfer == "shared" and not _sees_batch(job["batch_out"], job["batch_id"]):
        return {"outcome": Outcome("error", f"--ray-transfer shared: {socket.gethostname()} cannot see "
                                            f"{job['batch_out']}; mount it there or use --ray-transfer return").to_dict(),
                "tar": None, "node": socket.gethostname()}
    tmp = None
    folder = Path(job["folder"])
    if not shared:
        tmp = Path(tempfile.mkdtemp(prefix="auto3r-batch-"))
        folder = tmp / job["name"]
        job = {**job, "folder": str(folder)}
    try:
        run = ObjectRun(job, folder, timeout=settings["timeout"], max_memory_mb=settings["max_memory_mb"],
                        threads=settings["threads"], blender=settings["blender"], env=settings["env"])
        run.start()
        outcome = run.wait()
        outcome.result["node"] = socket.gethostname()
        return {"outcome": outcome.to_dict(), "tar": None if shared else _pack(folder), "node": socket.gethostname()}
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


class RayPool:
    """The driver's view of the cluster: same interface as driver.LocalPool."""

    def __init__(self, opts, out: Path):
        if opts.ray != "local" and "RAY_AUTH_MODE" not in os.environ and (Path.home() / ".ray" / "auth_token").exists():
            os.environ["RAY_AUTH_MODE"] = "token"   # as `ray start` does when this machine has a token (before import)
        try:
            import ray
        except ImportError:
            raise BatchInputError(f"--ray needs Ray, an optional extra: pip install {PIN}") from None
        self.ray, self.opts = ray, opts
        kw = dict(log_to_driver=False, logging_level="ERROR", ignore_reinit_error=True)
        try:
            if opts.ray == "local":
                ray.init(include_dashboard=False, **kw)
            else:
                ray.init(address=opts.ray, **kw)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise BatchInputError(f"cannot connect to the Ray cluster at {opts.ray!r} ({str(e).splitlines()[0]}); "
                                  f"start one with 'ray start --head' or pass --ray local") from None
        self.threads = opts.resolved_threads()
        cpus = int(ray.cluster_resources().get("CPU", 1))
        # --workers caps the objects in flight; by default as many as the cluster's CPUs allow
        self.slots = opts.workers or max(1, cpus // self.threads)
        self.task = ray.remote(num_cpus=self.threads, max_retries=0)(object_task)
        self.settings = {"transfer": opts.ray_transfer, "timeout": opts.timeout, "max_memory_mb": opts.max_memory_mb,
                         "threads": self.threads, "blender": opts.blender,
                         "env": {FAULT_ENV: os.environ[FAULT_ENV]} if FAULT_ENV in os.environ else {}}
        self.running: dict = {}     # ref -> (name, folder)

    @property
    def free(self) -> int:
        return self.slots - len(self.running)

    def names(self) -> list[str]:
        return [n for n, _ in self.running.values()]

    def submit(self, name: str, job: dict, folder: Path) -> None:
        ref = self.task.remote(job, self.settings)
        self.running[ref] = (name, folder)

    def wait_any(self, timeout: float = 0.5) -> list[tuple[str, Outcome]]:
        if not self.running:
            return []
        ready, _ = self.ray.wait(list(self.running), num_returns=1, timeout=timeout)
        done = []
        for ref in ready:
            name, folder = self.running.pop(ref)
            try:
                res = self.ray.get(ref)
            except Exception as e:   # the task itself failed (its node died, a Ray error)
                done.append((name, Outcome("crashed", f"the Ray task failed: {type(e).__name__}: "
                                                      f"{str(e).splitlines()[0] if str(e) else ''}")))
                continue
            outcome = Outcome(**res["outcome"])
            if res["tar"] is not None:
                self._unpack(folder, res["tar"])
            done.append((name, outcome))
        return done

    def _unpack(self, folder: Path, data: bytes) -> None:
        incoming = folder.with_name(f".{folder.name}.incoming")
        shutil.rmtree(incoming, ignore_errors=True)
        incoming.mkdir(parents=True)
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
            tar.extractall(incoming, filter="data")
        old_log = folder / "log.txt"
        if old_log.exists() and (incoming / "log.txt").exists():  # keep earlier attempts' logs
            (incoming / "log.txt").write_bytes(old_log.read_bytes() + (incoming / "log.txt").read_bytes())
        replace_folder(folder, incoming)

    def stop_all(self) -> list[tuple[str, Outcome]]:
        out = []
        for ref, (name, _) in list(self.running.items()):
            self.ray.cancel(ref, force=True)
            out.append((name, Outcome("stopped", "the batch was interrupted")))
        self.running.clear()
        return out

    def close(self) -> None:
        self.ray.shutdown()


def replace_folder(folder: Path, incoming: Path) -> None:
    """Put ``incoming`` (a complete object folder) in place of ``folder`` (renames only)."""
    old = folder.with_name(f".{folder.name}.old")
    if old.exists():
        shutil.rmtree(old)
    if folder.exists():
        os.replace(folder, old)
    os.replace(incoming, folder)
    shutil.rmtree(old, ignore_errors=True)
