"""The names a fit is chosen by, apart from the fit itself, so that a command line can offer
them (``tentacle fit --model``, ``--loss``) without importing identification and optax."""

#: The models :func:`segment.fit_segments` knows by name (``segment.MODELS`` maps them to the
#: models themselves).
MODEL_NAMES = ("step", "output-error")
#: Losses: least squares, or Huber's (robust to outliers; :mod:`segment.sysid._robust`).
LOSSES = ("squared", "huber")
