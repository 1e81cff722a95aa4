"""Speech stage: audio (and optionally a transcript) to facial animation curves.

- ``controls``: the animation control set (ARKit-style blendshape names) and mouth-cue shapes.
- ``phonemes``: timed phonemes from espeak-ng, MBROLA, flite and pocketsphinx forced alignment.
- ``rules``: the rules-based system, timed phonemes to curves with coarticulation.
- ``features``: MFCC + deltas + energy at a 10 ms hop.
- ``model`` / ``train`` / ``infer``: the 1D convolutional U-Net, its training and streaming inference.
- ``export``: named curves (JSON/CSV) and Rhubarb-compatible mouth cues (TSV/JSON).
"""
