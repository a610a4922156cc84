"""Field types of the stored JSON and text, validated alike by the API's schemas and the workers' records."""

from __future__ import annotations

import json
import math
from typing import Annotated, Any

from pydantic import AfterValidator, BeforeValidator, Field, StringConstraints


def _text_problem(value: str) -> str | None:
    """Why ``value`` cannot be stored as text (NUL, or a lone UTF-16 surrogate such as ``"\\ud800"``), or None."""
    if "\x00" in value:
        return "NUL character"
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return "lone surrogate (not a character: \\ud800-\\udfff unpaired)"
    return None


def _no_nul(value: str) -> str:
    if problem := _text_problem(value):
        raise ValueError(f"text must not contain a {problem}")
    return value


Sha256 = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]
# The pattern says in the OpenAPI schema what the validator enforces (with its own, clearer message).
Text = Annotated[str, AfterValidator(_no_nul), Field(json_schema_extra={"pattern": "^[^\\u0000]*$"})]
# A tag is kept stripped and lower-case. The constraints come before the normalising validator (after it,
# pydantic leaves the pattern out of the OpenAPI schema); they check the normalised value, and the
# pattern, any case and spaced, describes what is accepted.
Tag = Annotated[str, StringConstraints(min_length=1, max_length=64,
                                       pattern=r"^\s*[A-Za-z0-9][A-Za-z0-9 ._:/+-]*\s*$"),
                BeforeValidator(lambda v: v.strip().lower() if isinstance(v, str) else v)]


def _finite(value: Any) -> Any:
    """Reject NaN and infinities (JSON has no such numbers), NULs, lone surrogates and non-JSON values anywhere in
    a JSON document, naming where. One pass of the C JSON encoder checks it all (a 5 MB model in ~50 ms, where
    pydantic's JsonValue and a Python walk took seconds on the event loop); only a document that fails is walked
    to name the place."""
    try:
        text = json.dumps(value, allow_nan=False, ensure_ascii=False, check_circular=False)
        text.encode("utf-8")
        if "\\u0000" not in text:
            return value
    except (ValueError, TypeError, UnicodeEncodeError, RecursionError):
        pass
    _walk(value, "")
    return value  # the encoder's doubt was a false alarm (an escaped backslash before u0000)


def _walk(value: Any, where: str) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"non-finite number {value!r} at {where or 'top level'}; JSON numbers must be finite")
    if isinstance(value, str):
        if problem := _text_problem(value):
            raise ValueError(f"{problem} in the text at {where or 'top level'}")
    elif isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str) or (problem := _text_problem(key)):
                raise ValueError(f"{problem or 'a key that is not text'} in a key at {where or 'top level'}")
            _walk(item, f"{where}.{key}" if where else key)
    elif isinstance(value, list):
        for index, item in enumerate(value):
            _walk(item, f"{where}.{index}" if where else str(index))
    elif not (value is None or isinstance(value, bool | int | float)):
        raise ValueError(f"a {type(value).__name__}, not a JSON value, at {where or 'top level'}")


FINITE_JSON = AfterValidator(_finite)  # finite numbers, text without NUL or lone surrogates, JSON values only
JsonObject = Annotated[dict[str, Any], FINITE_JSON]
MAX_ID = 2**31 - 1  # ids are 32-bit integers on every backend
EXAMPLE_SHA = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"
