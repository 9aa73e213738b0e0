"""The mission service's API routers, one per resource, all mounted under ``/api/v1``."""
