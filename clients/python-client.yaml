# openapi-python-client's settings for paintlab's typed Python client (docs/api.md, "A typed Python client";
# tests/server/test_server_python_client.py generates it with these and runs it against a live server).
# Archives (the export routes) come back as File, like any other download.
content_type_overrides:
  application/zip: application/octet-stream
# No formatter run after generating: the client is generated where it is used, not committed.
post_hooks: []
