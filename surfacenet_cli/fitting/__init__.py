"""The fitting core (torch): SVBRDF maps fitted to flash photos through the differentiable renderer.

It starts from a network's maps and changes them until the project's renderer
(:mod:`surfacenet_cli.rendering`), lit and shot as the photos were, re-renders the photos:

* :mod:`.observations` - the photos, their validity masks and their cameras and lights in patch
  units, as tensors (what the fit sees);
* :mod:`.parameters` - the maps as unconstrained offsets from the start, per map at its own
  resolution cap;
* :mod:`.priors` - the photo loss and the priors (to the start, smoothness of the correction, the
  exposures), each a pure function;
* :mod:`.settings` - the prior weights and the schedule as a function of the number of photos;
* :mod:`.fit` - the coarse-to-fine optimisation loop (:func:`fit_maps`);
* :mod:`.synthetic` - photo sets rendered from known maps, for tests and evaluation.

Nothing here imports the trainer: the fit uses the renderer and, through the capture path, the
network's ONNX export.
"""
