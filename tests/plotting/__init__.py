"""Tests of ``mpc_needle.plotting``."""
