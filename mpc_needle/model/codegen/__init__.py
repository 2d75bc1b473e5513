"""The energy written symbolically in CasADi, and its generated C code.

* :mod:`~mpc_needle.model.codegen.layout` -- the packed input/output vectors;
* :mod:`~mpc_needle.model.codegen.spline_basis` -- the B-spline basis of the needle spline;
* :mod:`~mpc_needle.model.codegen.quadrature` -- the quadrature stations, for numpy and CasADi;
* :mod:`~mpc_needle.model.codegen.symbolic_lu` -- a banded symbolic LU;
* :mod:`~mpc_needle.model.codegen.symbolic_model` -- the energy and its exact solve (eqs. 3-8);
* :mod:`~mpc_needle.model.codegen.build` -- generate, compile, cache, load, or fall back to CasADi's VM.
"""
