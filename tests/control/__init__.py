"""Tests of ``mpc_needle.control``."""
