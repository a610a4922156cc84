"""The API's OpenAPI schema as JSON, without a server or a database (the dashboard's TypeScript types are
generated from it: ``npm run build`` in ``web/`` runs ``python -m server.openapi_dump``).

    python -m server.openapi_dump [OUT]      (default: stdout)

The schema depends on the code alone: the app is built on an in-memory SQLite engine that is never
connected to, with the schema check off and throw-away directories.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from server.app import create_app
from store.settings import get_settings


def openapi_schema() -> dict:
    """The OpenAPI document that ``GET /openapi.json`` answers."""
    with tempfile.TemporaryDirectory(prefix="paintlab-openapi-") as tmp:
        settings = get_settings(environment="development", data_dir=Path(tmp), database_url="sqlite://",
                                check_schema=False)
        app = create_app(settings)
        try:
            return app.openapi()
        finally:
            app.state.engine.dispose()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = json.dumps(openapi_schema(), indent=1, sort_keys=True) + "\n"
    if argv:
        Path(argv[0]).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
