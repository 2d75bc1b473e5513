"""Tests of ``mpc_needle.experiments``."""
