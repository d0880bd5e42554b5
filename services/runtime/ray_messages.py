"""Ray's forwarded node messages, one line each in the driver's output.

A Ray driver prints every error the cluster publishes to drivers, whatever ``log_to_driver``
says: the head's "node ... marked dead because the detector has missed too many heartbeats",
and, when a cut server's raylet later exits on its check failure, "Raylet is terminated ...
Last 20 lines of the Raylet logs" with the C++ stack dump in them. In a `ray job` they land
in the job's log, where a user reads them as groove's own failure. Here each becomes one line
that names the node, the cause and the file that holds the whole message (this driver's Ray
log folder; the node's own ``raylet.out`` has the rest), as `deploy/ray/supervise.py` does
for the node's console. Messages that are not about a node pass through, first line only.

Ray 2.60 prints them from a thread (``listen_error_messages``) through the module function
``ray._private.worker.print_to_stdstream``; that name is the one hook there is, and `install`
wraps it for messages from ``raylet`` only. Where a later Ray renames it, `install` says so
and changes nothing (a test pins the hook).
"""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

_DEAD = re.compile(r"node id:?\s*(?P<id>[0-9a-f]+).*?address:?\s*(?P<ip>[\d.:a-f]+).*?"
                   r"marked dead because (?P<why>[^.]+)", re.S | re.I)
_RAYLET_ID = re.compile(r"Raylet (?P<id>[0-9a-f]{4,})", re.I)
_CAUSES = tuple(re.compile(p) for p in (r"Check failed.*", r"[^\]]*marked dead by the GCS.*", r"[^\]]*exited unexpectedly.*"))
_STACK = re.compile(r"^\s*(\*\*\*|@ |PC: |/\S+\(\+0x|\S+\.so(\.\d+)*\(|\[0x)")
_LOCK = threading.Lock()


def condense(message: str, node_of=lambda node_id: None) -> str:
    """One line for one forwarded message. ``node_of(id prefix)``: the node's address, where
    the message names only its id."""
    text = " ".join(message.split())
    dead = _DEAD.search(message)
    if dead:
        why = dead["why"].strip()
        why = "the head missed its heartbeats" if "heartbeat" in why else why
        return f"node {dead['ip']} (id {dead['id'][:12]}) was marked dead: {why}"
    if text.startswith("Raylet is terminated"):
        raylet = _RAYLET_ID.search(message)
        where = (node_of(raylet["id"]) or f"id {raylet['id'][:12]}") if raylet else "a node"
        found = next((m for m in (c.search(message) for c in _CAUSES) if m), None)
        cause = " ".join(found[0].split())[:160] if found else text.split(". ")[1][:160]
        return f"the raylet of {where} ended: {cause}"
    lines = [ln.strip() for ln in message.strip().splitlines() if ln.strip() and not _STACK.match(ln)]
    return (lines[0] if lines else text)[:200]


def install(say, log_dir: Path | None) -> bool:
    """Route messages from ``raylet`` through `condense` to ``say``; the whole text goes to
    ``log_dir/groove-ray-messages.log``. False where this Ray has no hook to wrap."""
    import ray._private.worker as worker

    original = getattr(worker, "print_to_stdstream", None)
    if original is None or getattr(original, "_groove", False):
        return original is not None
    log = (Path(log_dir) / "groove-ray-messages.log") if log_dir else None

    def node_of(prefix: str) -> str | None:
        try:
            import ray

            return next((f"node {n['NodeManagerAddress']}" for n in ray.nodes() if n["NodeID"].startswith(prefix)),
                        None)
        except Exception:  # the GCS may be what is gone; the id still names the node
            return None

    def print_to_stdstream(data, ignore_prefix: bool):
        if data.get("pid") != "raylet":
            return original(data, ignore_prefix)
        for message in data.get("lines", []):
            kept = ""
            if log is not None:
                try:
                    with _LOCK, log.open("a") as f:
                        f.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')}\n{message.rstrip()}\n")
                    kept = f" (the whole message: {log})"
                except OSError:
                    pass
            say(f"groove: Ray: {condense(message, node_of)}{kept}")

    print_to_stdstream._groove = True
    worker.print_to_stdstream = print_to_stdstream
    return True
