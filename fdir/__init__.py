"""FDIR for small-satellite ADCS: simulator, models, service and API (see ARCHITECTURE.md)."""
