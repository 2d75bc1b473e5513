"""Tests of ``mpc_needle.estimation``."""
