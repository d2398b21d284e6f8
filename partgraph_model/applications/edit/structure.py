"""Whether an edited shape kept the structure of the shape it was edited from."""

from __future__ import annotations

from collections import Counter

from partgraph.hierarchy import Shape


def _edge_keys(shape: Shape, by_id: bool) -> Counter:
    keys: Counter = Counter()
    for parent in shape.parts():
        for e in parent.edges:
            a, b = parent.children[e.part_a], parent.children[e.part_b]
            keys[(e.type, a.id, b.id) if by_id else (e.type, a.full_label, b.full_label)] += 1
    return keys


def structure_change(before: Shape, after: Shape) -> dict[str, object]:
    """Whether ``after`` kept ``before``'s structure (``kept``: its tree, the same
    labels and child counts in preorder) and its relation edges (``edges_kept``); leaf
    counts, labels and edges added / removed (by node ids when the trees agree, else by
    label paths)."""

    def tree(shape: Shape) -> list[tuple[str, int]]:
        return [(p.full_label, len(p.children)) for p in shape.parts()]

    same_tree = tree(before) == tree(after)
    labels_b = Counter(p.full_label for p in before.parts())
    labels_a = Counter(p.full_label for p in after.parts())
    edges_b, edges_a = _edge_keys(before, same_tree), _edge_keys(after, same_tree)
    added, removed = edges_a - edges_b, edges_b - edges_a
    return {
        "kept": same_tree,
        "same_tree": same_tree,
        "edges_kept": not added and not removed,
        "leaves_before": len(before.leaves()),
        "leaves_after": len(after.leaves()),
        "labels_added": sorted((labels_a - labels_b).elements()),
        "labels_removed": sorted((labels_b - labels_a).elements()),
        "edges_added": [list(k) for k in sorted(added.elements())],
        "edges_removed": [list(k) for k in sorted(removed.elements())],
    }
