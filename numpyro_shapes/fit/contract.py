r"""The plugin contract: a NumPyro model whose data, noise and observed site have the caller's
names, seen by the package under its own (``image``, ``noise_sigma``, site ``"image"``).

The fitter, the bias engine and the posterior samplers call a model as
``model(image=d, noise_sigma=σ, **model_kwargs)`` and read its observed site ``"image"``. A
model written otherwise, say ``def model(y=None, *, sigma, ...)`` observing ``numpyro.sample("y",
...)``, is wrapped once by :func:`canonical_model`:

* the keyword ``image`` is passed to the model as its ``data_arg`` (``"y"``), ``noise_sigma`` as
  its ``noise_arg`` (``"sigma"``; ``None``: the model takes no noise argument and the package's
  noise is not passed);
* its observed site ``obs_site`` (``"y"``) is renamed ``"image"`` in every trace, by an effect
  handler like ``numpyro.handlers.scope`` (the rename happens as the site is sampled, so
  traces, ``substitute`` and ``condition`` see the new name); a latent site already called
  ``"image"`` is a clash and is refused.

The wrapper is cached per ``(model, data_arg, noise_arg, obs_site)``, so repeated fits reuse one
object and hence their compiled programs; it carries the model's ``coarse_kwargs`` and
``screen_kwargs`` and ``__wrapped__`` (the model). The default names return the model itself.
"""

from __future__ import annotations

from typing import Any, Callable

from numpyro.primitives import Messenger

from ..errors import ShapesValueError

__all__ = ["canonical_model", "DATA_ARG", "NOISE_ARG", "OBS_SITE"]

#: The package's own names: the data keyword, the noise keyword and the observed site.
DATA_ARG, NOISE_ARG, OBS_SITE = "image", "noise_sigma", "image"

_WRAPPED: dict = {}


class _RenameSite(Messenger):
    """Rename one sample site as it is sampled (``numpyro.handlers.scope`` does the same with a prefix)."""

    def __init__(self, fn: Callable | None = None, *, old: str, new: str):
        self.old, self.new = old, new
        super().__init__(fn)

    def process_message(self, msg: dict) -> None:
        if msg.get("name") == self.old:
            msg["name"] = self.new
        elif msg.get("name") == self.new and msg.get("type") in ("sample", "deterministic", "param"):
            raise ShapesValueError(
                f"the model has a site named {self.new!r} besides its observed site {self.old!r} (obs_site); "
                f"rename that site: the package reads the observation under the name {self.new!r}"
            )


def _check_name(what: str, value: Any, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if not isinstance(value, str) or not value.isidentifier():
        raise ShapesValueError(f"{what} must be a Python identifier naming the model's keyword or site, got {value!r}")


def canonical_model(model: Callable, *, data_arg: str = DATA_ARG, noise_arg: str | None = NOISE_ARG,
                    obs_site: str = OBS_SITE) -> Callable:
    """``model`` as the package calls it: keywords ``image`` and ``noise_sigma``, observed site ``"image"``.

    Args:
        model: a NumPyro model.
        data_arg: the model's keyword for the observed data (default ``"image"``).
        noise_arg: its keyword for the pixel noise (default ``"noise_sigma"``), or ``None`` when
            it takes none (its observation's scale is then its own affair).
        obs_site: the name of its observed site (default ``"image"``).

    Returns:
        The model itself for the default names, else a cached wrapper (see the module docstring).

    Raises:
        ShapesValueError: a name that is not an identifier.
    """
    _check_name("data_arg", data_arg)
    _check_name("noise_arg", noise_arg, allow_none=True)
    _check_name("obs_site", obs_site)
    if (data_arg, noise_arg, obs_site) == (DATA_ARG, NOISE_ARG, OBS_SITE):
        return model
    key = (model, data_arg, noise_arg, obs_site)
    if key in _WRAPPED:
        return _WRAPPED[key]

    def wrapped(image=None, *, noise_sigma=None, **kwargs):
        kw = dict(kwargs)
        kw[data_arg] = image
        if noise_arg is not None:
            kw[noise_arg] = noise_sigma
        if obs_site == OBS_SITE:
            return model(**kw)
        with _RenameSite(old=obs_site, new=OBS_SITE):
            return model(**kw)

    wrapped.__wrapped__ = model
    wrapped.__name__ = getattr(model, "__name__", "model")
    wrapped.__qualname__ = f"canonical_model({getattr(model, '__qualname__', wrapped.__name__)})"
    wrapped.__doc__ = getattr(model, "__doc__", None)
    for attr in ("coarse_kwargs", "screen_kwargs"):
        if hasattr(model, attr):
            setattr(wrapped, attr, getattr(model, attr))
    _WRAPPED[key] = wrapped
    return wrapped
