"""A Zenoh router process: the meeting point of every goalreach session (no plugins, no storage)."""
