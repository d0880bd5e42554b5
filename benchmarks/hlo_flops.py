"""Matmul FLOPs of a compiled XLA module, each loop body counted once per trip.

XLA's ``cost_analysis()`` counts a while loop's body once, however many times it runs, so
for a meta-step (K updates × T steps of an RNN, nested loops) it is a lower bound that
misses most of the work. Here every ``dot`` of the optimised HLO text is weighted by the
trip counts (``known_trip_count``) of the loops around it.
"""

from __future__ import annotations

import math
import re
from collections import defaultdict


def _computations(text: str):
    comps, entry, current = {}, None, None
    for line in text.splitlines():
        head = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if head and not line.startswith(" "):
            current = head.group(2)
            comps[current] = []
            entry = current if head.group(1) else entry
        elif line.startswith("}"):
            current = None
        elif current is not None and "=" in line:
            comps[current].append(line.strip())
    return comps, entry


def _dims(shape: str) -> list[int]:
    m = re.match(r"\w+\[([\d,]*)\]", shape)
    return [int(d) for d in m.group(1).split(",") if d] if m else []


def loop_weighted_dot_flops(text: str) -> float:
    """2·M·N·K summed over the module's dots, times the trip counts of enclosing loops.
    A loop without a known trip count counts once (so the figure stays a lower bound)."""
    comps, entry = _computations(text)
    calls = defaultdict(list)
    shapes = {}
    for name, insts in comps.items():
        for inst in insts:
            m = re.match(r"(?:ROOT )?%?([\w.\-]+) = (\S+)", inst)
            if m:
                shapes[m.group(1)] = m.group(2)
            if " while(" in inst:
                trips = re.search(r'known_trip_count":\{"n":"(\d+)"', inst)
                n = int(trips.group(1)) if trips else 1
                for key in ("body", "condition"):
                    calls[name].append((re.search(key + r"=%?([\w.\-]+)", inst).group(1), n))
            else:
                for callee in re.findall(r"(?:calls|to_apply)=%?([\w.\-]+)", inst):
                    calls[name].append((callee, 1))
                for group in re.findall(r"branch_computations=\{([^}]*)\}", inst):
                    calls[name].extend((c.strip().lstrip("%"), 1) for c in group.split(","))
    weight = defaultdict(float)

    def visit(name, w):
        weight[name] += w
        for callee, n in calls[name]:
            if callee in comps:
                visit(callee, w * n)

    visit(entry, 1.0)
    total = 0.0
    for name, insts in comps.items():
        for inst in insts:
            m = re.match(r"(?:ROOT )?%?[\w.\-]+ = (\S+) dot\((.*?)\)", inst)
            if not m:
                continue
            out, args = m.groups()
            lhs = re.match(r"(\w+\[[\d,]*\])", args)
            lhs_dims = _dims(lhs.group(1)) if lhs else _dims(shapes.get(re.findall(r"%?([\w.\-]+)", args)[0], ""))
            contracting = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", inst)
            k = math.prod(lhs_dims[int(i)] for i in contracting.group(1).split(",") if i) if contracting else 1
            total += 2.0 * math.prod(_dims(out)) * k * weight[name]
    return total
