"""Tests of mpc_needle, laid out like the package (one directory per subpackage)."""
