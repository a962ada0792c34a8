"""Expression-graph traversal shared by the sample-based evaluators (``mc``, ``ttr``)."""
from __future__ import annotations


def topological(roots, stop=None):
    """Nodes reachable from ``roots`` in dependency order and the number of consumers of each
    (so evaluators can free intermediate values after their last use). ``stop(node)`` true:
    the node is included but its arguments are not visited (already-known values)."""
    from .affine import UncertainValue
    order = []
    seen = set()
    consumers = {}
    stack = [(r, False) for r in roots if type(r) is UncertainValue]
    while stack:
        node, done = stack.pop()
        nid = id(node)
        if done:
            order.append(node)
            continue
        if nid in seen:
            continue
        seen.add(nid)
        stack.append((node, True))
        if stop is not None and stop(node):
            continue
        for arg in node._args:
            if type(arg) is UncertainValue:
                consumers[id(arg)] = consumers.get(id(arg), 0) + 1
                if id(arg) not in seen:
                    stack.append((arg, False))
    return order, consumers
