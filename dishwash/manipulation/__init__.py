"""Executing a learned policy on the FR3: the paper's steps (i)-(l)."""
