"""Entity names as ALFWorld's demangler makes them (`AlfredDemangler(shuffle=False)`).

ALFWorld's PDDL ids look like `drawer_bar__plus_00_dot_33_bar__plus_00_dot_18_bar__minus_01_dot_31`. The name shown
to the agent is the part before the first `_bar_` (plus `basin` when the id contains `basin`), numbered per name:
the ids are sorted, and within a name the first id in sorted order gets the highest number, the last gets 1.
Ids without `_bar_` keep their id and get no number (the demangler then yields `"<id> "`, with a trailing space).
"""

from __future__ import annotations

from collections import Counter

__all__ = ["demangle_names"]


def _base_name(entity_id: str) -> str | None:
    parts = entity_id.split("_bar_", 1)
    if len(parts) == 1:
        return None
    name = parts[0]
    if "basin" in entity_id:
        name += "basin"
    return name


def demangle_names(entity_ids) -> dict[str, tuple[str, int]]:
    """Maps every id to `(name, number)`; number 0 means un-numbered.

    Args:
      entity_ids: every entity id of the game (all PDDL objects; lower-cased as the engine sees them).
    Returns:
      {id: (name, number)}; the display string is `f"{name} {number}"`, or `f"{name} "` when number is 0.
    """
    ids = sorted(set(entity_ids))
    counts = Counter(n for n in map(_base_name, ids) if n is not None)
    remaining = {name: count for name, count in counts.items()}
    out = {}
    for entity_id in ids:
        name = _base_name(entity_id)
        if name is None:
            out[entity_id] = (entity_id, 0)
        else:
            out[entity_id] = (name, remaining[name])
            remaining[name] -= 1
    return out
