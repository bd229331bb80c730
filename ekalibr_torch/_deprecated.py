"""Renamed dataclass fields: the old name keeps working (keyword and attribute) with a DeprecationWarning.

One place for renames, so every renamed setting says the same thing: which name is old, which is new, and
that the old one will go. Used as a class decorator on dataclasses (configs, records)::

    @renamed_fields(time_padding_s="time_offset_padding_s")
    @dataclass
    class InitConfig: ...
"""
from __future__ import annotations

import functools
import warnings
from typing import Callable, Mapping, TypeVar

T = TypeVar("T", bound=type)


def deprecation_message(owner: str, old: str, new: str) -> str:
    """The one wording of a rename: '<owner>: <old> is deprecated, use <new> (same meaning)'."""
    return f"{owner}: '{old}' is deprecated, use '{new}' (same meaning); '{old}' will be removed"


def translate_renamed(owner: str, values: Mapping, renames: Mapping[str, str], stacklevel: int = 3) -> dict:
    """A copy of ``values`` (keyword arguments or a config mapping) with old keys moved to their new names.

    Warns (DeprecationWarning) once per old key; refuses both names at once (which one would win is a guess).
    """
    from ekalibr_torch.errors import ConfigError

    out = dict(values)
    for old, new in renames.items():
        if old not in out:
            continue
        if new in out:
            raise ConfigError(f"{owner}: both '{old}' (deprecated) and '{new}' are given; keep only '{new}'")
        warnings.warn(deprecation_message(owner, old, new), DeprecationWarning, stacklevel=stacklevel)
        out[new] = out.pop(old)
    return out


def renamed_fields(**renames: str) -> Callable[[T], T]:
    """Class decorator: accept each old field name (keyword -> its new field) and read it as a property."""

    def wrap(cls: T) -> T:
        init = cls.__init__

        @functools.wraps(init)
        def __init__(self, *args, **kwargs):
            init(self, *args, **translate_renamed(cls.__name__, kwargs, renames, stacklevel=3))

        cls.__init__ = __init__
        for old, new in renames.items():
            def getter(self, _old=old, _new=new):
                warnings.warn(deprecation_message(type(self).__name__, _old, _new), DeprecationWarning,
                              stacklevel=2)
                return getattr(self, _new)

            def setter(self, value, _old=old, _new=new):
                warnings.warn(deprecation_message(type(self).__name__, _old, _new), DeprecationWarning,
                              stacklevel=2)
                setattr(self, _new, value)

            setattr(cls, old, property(getter, setter, doc=f"Deprecated name of {new}."))
        cls._renamed_fields = dict(getattr(cls, "_renamed_fields", {}), **renames)
        return cls

    return wrap
