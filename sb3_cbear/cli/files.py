"""The one rule for the files the commands write.

- No command replaces a file it did not create in this run unless ``--overwrite`` is given: ``export`` and
  ``collect`` refuse an existing ``--out``, ``train`` numbers its run folder (``<out>_1``, ...).
- No command ever writes over its own input, ``--overwrite`` or not: the model of ``export`` and ``train -i``, the
  behavior policy of ``collect``, the dataset, the hyperparameter and search-space files. Paths are compared as
  files (:func:`os.path.samefile`), so a symbolic or hard link to an input is caught too.

A refusal is a :class:`~sb3_cbear.cli.arguments.CLIError` (one line naming the file and what to do, exit code 2),
raised before anything is loaded or trained. The files themselves are written atomically
(:mod:`sb3_cbear.fileio`).

Standard library only: the command modules that import this one are imported for ``--help``.
"""

from __future__ import annotations

import os
from typing import Mapping

from sb3_cbear.cli.arguments import CLIError

OVERWRITE_HELP = "replace --out when it exists (never the command's own input)"


def same_file(path: str, other: str) -> bool:
    """Whether two paths name one existing file (the same inode: through a symbolic or hard link too).

    :param path: a path, which may not exist
    :param other: another path, which may not exist
    """
    if not (os.path.exists(path) and os.path.exists(other)):
        return False
    return os.path.samefile(path, other)


def refuse_own_input(output: str, inputs: Mapping[str, str | None], remedy: str) -> None:
    """Refuse to write ``output`` when it is one of the command's inputs, whatever ``--overwrite`` says.

    :param output: the file the command would write
    :param inputs: what each input is called on the command line (``--policy``, ``-i``, ``the model``) → its path,
        or None where that input is not a file
    :param remedy: what to do instead, ending the message (``choose another --out``)
    :raises CLIError: ``output`` is an input
    """
    for name, path in inputs.items():
        if path is not None and same_file(output, path):
            shown = name if os.path.normpath(path) == os.path.normpath(output) else f"{name} {path}"
            raise CLIError(f"{output} is this command's input ({shown}): it is never written over, even with "
                           f"--overwrite; {remedy}")


def check_output_file(out: str, overwrite: bool, inputs: Mapping[str, str | None], example_name: str) -> None:
    """The checks of a command's ``--out`` file (``export``, ``collect``), before anything is loaded or trained.

    :param out: the ``--out`` path
    :param overwrite: ``--overwrite`` was given
    :param inputs: the command's input files (see :func:`refuse_own_input`)
    :param example_name: a file name to suggest inside a folder given as ``--out``
    :raises CLIError: ``out`` is an input, a folder, or an existing file without ``--overwrite``
    """
    refuse_own_input(out, inputs, "choose another --out")
    if os.path.isdir(out):
        raise CLIError(f"--out {out} is a folder; give the file to write, e.g. --out {os.path.join(out, example_name)}")
    if os.path.lexists(out) and not overwrite:
        raise CLIError(f"--out {out} exists; pass --overwrite to replace it, or choose another --out")
