"""Tests of ``mpc_needle.model.codegen``."""
