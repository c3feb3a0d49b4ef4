"""surfacenet: one photo of a flat surface in, an SVBRDF (diffuse, normal, roughness, specular) out.

Importing the package is cheap: heavy modules (onnxruntime, OpenImageIO, torch) are imported by
the modules that need them, so ``surfacenet --version`` answers at once.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
