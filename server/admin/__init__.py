"""Users and API keys, managed by admins over the API (the CLI's `paintlab user` and `paintlab apikey` too)."""
