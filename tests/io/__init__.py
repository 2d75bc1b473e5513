"""Tests of ``mpc_needle.io``."""
