"""Tests of ``mpc_needle.sim``."""
