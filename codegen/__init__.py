"""asmcgen code generator: parameters -> SymPy derivation -> discrete system -> C."""

__version__ = "0.1.0"
