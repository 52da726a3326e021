"""ONNX export of a stage's actor, with a parity check against JAX and the council gate.

``export_policy(ExportRequest(...))`` is the whole job; ``python -m defoneos_mava.export_onnx``
is its command line. See docs/council.md for the release flow.
"""

from .export import NOT_FOR_DEPLOYMENT, ExportRequest, ExportResult, export_policy

__all__ = ["NOT_FOR_DEPLOYMENT", "ExportRequest", "ExportResult", "export_policy"]
