"""One-off studies (``python -m studies.NAME``); not installed."""
