"""Bounds on the values and containers a JSON document holds, read off its bytes before it is parsed.

A JSON parser builds one Python object per value while it holds the GIL: a 60 MB body of ``[],[],...``
(20 M empty arrays, a 58 KB gzip) kept a worker's event loop from its health ping for 6 s, and uvicorn's
supervisor killed the worker. Counting three bytes takes ~30 ms for 60 MB, and refuses such a body before
anything is built. Containers get a bound of their own, far below the values': a point cloud's JSON
holds many numbers but few arrays and objects."""

from __future__ import annotations

# a request's JSON beside its point values: names, shapes, fields, parameters
JSON_OVERHEAD_VALUES = 4096


def json_containers_bound(text: bytes) -> int:
    """At least the number of arrays and objects in the JSON ``text`` (brackets in strings only add)."""
    return text.count(b"[") + text.count(b"{")


def json_values_bound(text: bytes, containers: int | None = None) -> int:
    """At least the number of values in the JSON ``text``: the first value, and each other one follows
    an array's ``[`` or a comma, or an object's ``{`` or comma (its key's colon); commas and brackets
    inside strings only make the bound looser. ``containers``: :func:`json_containers_bound` of
    ``text``, when already counted."""
    if containers is None:
        containers = json_containers_bound(text)
    return 1 + text.count(b",") + containers


def json_budget_problem(text: bytes, max_values: int, max_containers: int) -> str | None:
    """Why ``text`` is refused unparsed (over either bound), or None."""
    if (containers := json_containers_bound(text)) > max_containers:
        return (
            f"the JSON holds up to {containers} arrays and objects, more than the {max_containers} read here"
        )
    if (n := json_values_bound(text, containers)) > max_values:
        return f"the JSON holds up to {n} values, more than the {max_values} read here"
    return None
