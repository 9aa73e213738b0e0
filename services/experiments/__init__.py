"""Closed-loop experiments over the real bus: goal sequences, fault injection, the paper's field tables."""
