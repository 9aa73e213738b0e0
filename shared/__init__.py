"""Common code of every goalreach process: bus contract, settings, parameters and geometry.

Nothing in this package opens a socket or reads the environment at import time.
"""
