"""The differentiable renderer (torch), shared by training and by the fitting core.

:mod:`.render` shades SVBRDF maps (Cook-Torrance GGX over a flat patch), :mod:`.scenes` holds the
cameras and lights it shades them under (patch units: the material spans ``[-1, 1]²`` at
``z = 0``, x right, y up, z towards the camera), and :mod:`.photo` turns radiance into a phone-like
photo (exposure, noise, clipping, sRGB, JPEG). Nothing here knows about networks or training.
"""
