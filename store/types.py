"""Field types of the stored JSON and text, validated alike by the API's schemas and the workers' records."""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import AfterValidator, BeforeValidator, Field, JsonValue, StringConstraints


def _no_nul(value: str) -> str:
    if "\x00" in value:
        raise ValueError("text must not contain NUL characters")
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


def _finite(value: JsonValue, where: str = "") -> JsonValue:
    """Reject NaN and infinities (JSON has no such numbers) and NUL characters anywhere in a JSON document."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"non-finite number {value!r} at {where or 'top level'}; JSON numbers must be finite")
    if isinstance(value, str) and "\x00" in value:
        raise ValueError(f"NUL character in the text at {where or 'top level'}")
    if isinstance(value, dict):
        for key, item in value.items():
            _finite(item, f"{where}.{key}" if where else str(key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            _finite(item, f"{where}.{index}" if where else str(index))
    return value


JsonObject = Annotated[dict[str, JsonValue], AfterValidator(_finite)]
EXAMPLE_SHA = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"
