"""Where a run's actors go, and how much CPU each one asks Ray for.

* Learners and scorers are placed with Ray's ``SPREAD`` strategy: over the nodes that
  have room, never pinned to one, so a replacement for one that died can land on any node
  that is left. The buffer keeps Ray's default policy, which prefers the driver's node
  while it has room: then it shares the driver's fate and no other node's.
  The one pin: a replacement learner moved back onto a node that joined again
  (`on_node`, from `faults.Workers.rejoin`) goes exactly there or nowhere.
* Fractional CPUs are what let N learners, the buffer and M scorers fit on a few cores.
  They are a reservation, not a limit: an actor computes on whatever cores the OS gives
  it. The run's share is the largest (at most 1) that fits every actor onto the CPUs of
  the nodes alive at the start, node by node (an actor's share must fit on one node),
  with the largest node left out when there are several: then the loss of any one node
  leaves room for all its actors' replacements at the same share. A replacement's share
  is computed from the cluster that is left: the largest, at most the run's share, that
  fits the replacements into the CPUs free now, node by node. When nothing is free it is
  0: the replacement shares cores it did not reserve rather than wait for a node that may
  never come.
"""

from __future__ import annotations

import ray
# A DeveloperAPI: the public ray.available_resources() sums over nodes, and a share has to
# fit on one.
from ray._private.state import available_resources_per_node
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

SPREAD = "SPREAD"
UNITS = 10_000  # Ray keeps resource amounts as integer multiples of 1/10000


def units(amount: float) -> int:
    """A resource amount in Ray's units, floored (the 1e-6 absorbs float error: 0.3 is 3000)."""
    return int(amount * UNITS + 1e-6)


def fit_share(capacities, count: int, cap: float = 1.0) -> float:
    """The largest share ≤ ``cap``, a multiple of 1/10000, such that ``count`` actors of
    that many CPUs fit onto nodes with ``capacities`` CPUs (node by node); 0.0 when not
    even 1/10000 each fits."""
    if count <= 0:
        return float(cap)
    nodes = [units(c) for c in capacities if c > 0]

    def fits(s: int) -> bool:
        return sum(c // s for c in nodes) >= count

    lo, hi = 0, units(cap)  # fits(lo) holds (lo = 0 means "none"), search up to hi
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if fits(mid):
            lo = mid
        else:
            hi = mid - 1
    return lo / UNITS


def node_cpus(free: bool = False) -> list[float]:
    """CPUs of each alive node of the connected cluster: its total, or what is free now."""
    if free:
        return [r.get("CPU", 0.0) for r in free_by_node().values()]
    return [float(n["Resources"].get("CPU", 0.0)) for n in ray.nodes() if n["Alive"]]


def on_node(node_id: str):
    """Ray's strategy for an actor that must run on ``node_id`` (hard: it waits for that
    node, or fails when the node is gone, rather than land on a crowded one)."""
    return NodeAffinitySchedulingStrategy(node_id, soft=False)


def driver_node() -> str:
    """The id of the Ray node this process (the driver) runs on."""
    return ray.get_runtime_context().get_node_id()


def near_node(node_id: str):
    """Ray's strategy for a task best run on ``node_id``, beside the data it reads (soft:
    elsewhere when that node is gone)."""
    return NodeAffinitySchedulingStrategy(node_id, soft=True)


def free_by_node() -> dict[str, dict[str, float]]:
    """``{node id: {resource: amount free now}}`` for each alive node of the connected
    cluster (a node that died but is not yet declared dead still counts)."""
    per_node = available_resources_per_node()
    return {n["NodeID"]: {k: float(v) for k, v in per_node.get(n["NodeID"], {}).items()}
            for n in ray.nodes() if n["Alive"]}


def run_share(count: int, capacities=None) -> float:
    """The CPU share of each of a run's ``count`` actors, at most 1: what fits on the
    nodes (``capacities``: the connected cluster's) without the largest one, or, on one
    node (or where that leaves nothing), on all of them."""
    nodes = sorted(c for c in (node_cpus() if capacities is None else capacities) if c > 0)
    return (len(nodes) > 1 and fit_share(nodes[:-1], count)) or fit_share(nodes, count)


def replacement_share(count: int, cap: float) -> float:
    """The CPU share of each of ``count`` replacements, from what is free now, at most ``cap``."""
    return fit_share(node_cpus(free=True), count, cap)


def room(free: dict[str, float], needs: dict[str, float]) -> int:
    """How many actors that each ask ``needs`` fit into one node's ``free`` resources."""
    return min((units(free.get(k, 0.0)) // units(v) for k, v in needs.items() if units(v) > 0), default=0)


def device_room(needs: dict[str, float], free: dict[str, dict[str, float]] | None = None) -> int | None:
    """How many actors that each ask all of ``needs`` (CPU, GPU, memory, custom resources)
    the live nodes hold now, node by node; None when ``needs`` asks for no device (CPU shares
    shrink to fit instead). The whole request counts: a node with free GPUs and no free CPU
    holds none (a replacement placed there would wait for a CPU, and the run with it)."""
    if not any(k != "CPU" and units(v) > 0 for k, v in needs.items()):
        return None
    return sum(room(f, needs) for f in (free_by_node() if free is None else free).values())


def actor_state(actor) -> dict | None:
    """The GCS's record of ``actor``: its state (``PENDING_CREATION``, ``ALIVE``, ...) and node;
    None where it cannot tell. From the GCS, not the state API, which needs a dashboard."""
    try:
        from ray._private.state import state

        found = state.actor_table(actor._actor_id.hex())
    except Exception:
        return None
    if not found:
        return None
    node = (found.get("Address") or {}).get("NodeID") if found.get("State") == "ALIVE" else None
    return {"state": found.get("State"), "node_id": node}


def free_text() -> str:
    """What each live node has free, in one line (node id prefix and resources)."""
    free = "; ".join(f"{n[:8]} {spell(r)}" for n, r in free_by_node().items())
    return free or "no live node"


def describe_call(what: str, actor, asks: dict) -> str:
    """A call the driver waits for, in words: ``what`` (e.g. "learner 1") on its actor's node,
    or, for an actor Ray has not created, what it asks for against what each node has free."""
    state = actor_state(actor)
    if state is None:
        return what
    if state.get("state") in ("PENDING_CREATION", "DEPENDENCIES_UNREADY"):
        return (f"{what}, not created yet: it asks {spell(asks) if asks else 'resources no node has'}; "
                f"free: {free_text()}")
    node = state.get("node_id")
    return f"{what} on node {node[:8]} ({state.get('state', '?').lower()})" if node else what


def spell(resources: dict) -> str:
    """``{"CPU": 0.5, "GPU": 1.0}`` as ``CPU 0.5, GPU 1``; memory in GiB; Ray's internal keys left out."""
    parts = []
    for k, v in sorted(resources.items()):
        if k.startswith("node:") or k in ("object_store_memory",) or v <= 0:
            continue
        parts.append(f"{k} {v / 2**30:.1f} GiB" if k == "memory" else f"{k} {v:g}")
    return "{" + ", ".join(parts) + "}" if parts else "{}"
