"""The one base class of every error the user can fix, and the one safe loader of torch files.

Every user-facing error class of the package derives from :class:`MiLegoError` (mesh,
face model, data, config, style, exemplar, render, encoder, checkpoint and CLI errors),
so the ``mi-lego`` command catches that class once and prints its message as one line.

Every file a user can hand in that ``torch.load`` reads goes through :func:`load_torch`:
``weights_only=True`` (no pickled code runs), and any failure becomes a one-line
:class:`CheckpointError` naming the file.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import pickle
import re
import warnings
from pathlib import Path
from typing import Any, Iterator

DEFAULT_HINT = "use a file written by mi-lego (pretrain, finetune, train-mage) or re-create it"
RESUME_HINT = "delete it (or run without --resume) to start over"


class MiLegoError(Exception):
    """Base class of the errors whose message tells the user what to fix."""


class CheckpointError(MiLegoError, ValueError):
    """A file that is not a readable mi-lego checkpoint."""


#: Optional parts of mi-lego: extra name -> the pip packages it installs.
EXTRAS = {"clip": "open_clip_torch", "dlib": "dlib-bin face_recognition_models"}


class MissingExtraError(MiLegoError, ImportError):
    """An optional dependency is not installed; the message names the extra that installs it."""


def import_extra(module: str, extra: str) -> Any:
    """``import module``, or a :class:`MissingExtraError` naming ``mi-lego[extra]``."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(f"{module} is not installed: it comes with the optional extra [{extra}]; "
                                f"pip install 'mi-lego[{extra}]' (or: pip install {EXTRAS[extra]})") from None


def load_error_reason(e: BaseException) -> str:
    """A short reason for a failed safe torch load, without torch's advice to load unsafely."""
    msg = str(e)
    unsafe = re.search(r"Unsupported global: GLOBAL (\S+?)[ :]", msg)
    if unsafe:
        return f"it pickles {unsafe.group(1)}, refused: unpickling it could run code"
    if isinstance(e, pickle.UnpicklingError):
        return "not a torch file, or it pickles objects other than tensors, refused"
    if isinstance(e, EOFError) or "zip archive" in msg:
        return "truncated or corrupt file"
    first = msg.strip().splitlines()[0].split(". ")[0] if msg.strip() else ""
    return first[:160] if first and "weights_only" not in first else type(e).__name__


def not_a_checkpoint(path: str | os.PathLike, reason: str, hint: str = DEFAULT_HINT) -> CheckpointError:
    return CheckpointError(f"{path}: not a mi-lego checkpoint ({reason}); {hint}")


def load_torch(path: str | os.PathLike, hint: str = DEFAULT_HINT) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU; raises :class:`CheckpointError`."""
    import torch

    if not Path(path).is_file():
        raise CheckpointError(f"{path}: no such file")
    try:
        with warnings.catch_warnings():  # its protocol warning also advises the unsafe load
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for truncated / foreign / refused files
        raise not_a_checkpoint(path, load_error_reason(e), hint) from None


@contextlib.contextmanager
def checkpoint_content(path: str | os.PathLike, hint: str = DEFAULT_HINT) -> Iterator[None]:
    """Entries of a loaded file that do not fit (missing keys, other shapes) -> :class:`CheckpointError`."""
    try:
        yield
    except MiLegoError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError) as e:
        what = f"missing entry {e}" if isinstance(e, KeyError) else load_error_reason(e)
        raise not_a_checkpoint(path, f"unexpected content: {what}", hint) from None
