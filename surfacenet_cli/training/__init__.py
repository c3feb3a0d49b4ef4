"""Training side of surfacenet: the only package that imports torch.

Renderer, procedural materials, datasets, metrics, networks, losses, training loop and export.
Nothing on the capture path imports this package.
"""
