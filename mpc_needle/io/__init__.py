"""Files in and out, knowing file formats and not experiments (the bottom layer, beside ``errors``).

* :mod:`~mpc_needle.io.schema` -- declarative schemas of the TOML input files and their validation;
* :mod:`~mpc_needle.io.provenance` -- package versions, git revision and time stamped on every result;
* :mod:`~mpc_needle.io.archive` -- JSON sidecars, ``.npz`` arrays, settings rebuilt from their JSON.
"""
