"""fdir.api: the HTTP API (FastAPI) over the alert store."""
