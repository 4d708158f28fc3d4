"""A bound on the values a JSON document holds, read off its bytes before it is parsed.

A JSON parser builds one Python object per value while it holds the GIL: a 60 MB body of ``[],[],...``
(20 M empty arrays, a 58 KB gzip) kept a worker's event loop from its health ping for 6 s, and uvicorn's
supervisor killed the worker. Counting three bytes is ~30 ms for 60 MB, and refuses such a body before
anything is built."""

from __future__ import annotations

# a request's JSON beside its point values: names, shapes, fields, parameters
JSON_OVERHEAD_VALUES = 4096


def json_values_bound(text: bytes) -> int:
    """At least the number of values in the JSON ``text``: the first value, and each other one follows
    an array's ``[`` or a comma, or an object's ``{`` or comma (its key's colon); commas and brackets
    inside strings only make the bound looser."""
    return 1 + text.count(b",") + text.count(b"[") + text.count(b"{")
