"""crdagger: Compliant Residual DAgger as a toolkit (see DESIGN.md in docs/)."""

__version__ = "0.1.0"
