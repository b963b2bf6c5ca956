"""XLA's optimized HLO text read as a table of its loops: what a compiled function launches per iteration.

Read by ``bench --workload controller`` (the controller's prediction loop) and by
:mod:`erg_jax.app.bench.profile` (the evaluator's chunk function, per layout).
"""

from __future__ import annotations

import collections
import re

__all__ = ["hlo_loops"]

#: instructions that launch no kernel of their own (bookkeeping, control flow)
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while", "after-all", "partition-id",
         "replica-id", "copy-start", "copy-done", "opt-barrier", "conditional", "call"}


def hlo_loops(text: str) -> list[dict]:
    """Per ``while`` loop of an optimized HLO module: trip count (if XLA knows it) and the
    instructions its body computation runs per iteration (not those of nested loops)."""
    comps, name, body = {}, None, []
    for line in text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if head and not line.startswith(" "):
            name, body = head.group(1), []
            comps[name] = body
        elif name is not None and line.strip() and line.strip() != "}":
            body.append(line.strip())
    loops = []
    for cname, lines in comps.items():
        for ins in lines:
            # the result type may hold "=" (a tuple of six or more prints /*index=5*/)
            m = re.search(r" = .*? while\(.*?body=%?([\w.\-]+)", ins)
            if not m:
                continue
            trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', ins)
            ops = collections.Counter()
            calls = collections.Counter()
            for b in comps.get(m.group(1), []):
                op = re.search(r"= [^ ]+ ([\w\-]+)\(", b) or re.search(r"= \([^)]*\) ([\w\-]+)\(", b)
                if not op:
                    continue
                kind = op.group(1)
                if kind == "custom-call":
                    tgt = re.search(r'custom_call_target="([^"]+)"', b)
                    calls[tgt.group(1) if tgt else "?"] += 1
                elif kind not in _FREE:
                    ops[kind] += 1
            loops.append({"in": cname, "body": m.group(1), "trip_count": int(trip.group(1)) if trip else None,
                          "kernels_per_iteration": sum(ops.values()) + sum(calls.values()),
                          "fusions": ops.get("fusion", 0), "library_calls": dict(calls),
                          "other": {k: v for k, v in ops.items() if k != "fusion"}})
    return loops
