"""Stub ONNX bundles with the exact signatures of real SAM and CLIP exports (DESIGN section 3)."""
