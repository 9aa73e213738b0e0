"""The mission service: goal missions, supervisor state and fault injection over HTTP, plus the dashboard."""
