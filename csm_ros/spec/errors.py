"""The one exception every scene loader raises for bad input.

A `SceneError` message always starts with the file and the key path that caused it, e.g.
``"scenes/x.yaml: bodies[0].mass: must be > 0, got -1"``. For problems with a whole file (it
cannot be read or parsed) the key is ``(file)``.
"""

from __future__ import annotations

import os

#: Key used when the problem concerns a whole file rather than one key in it.
WHOLE_FILE = "(file)"


class SceneError(ValueError):
    """A scene (or a file it references) was refused before anything ran.

    Attributes:
        file: the scene or data file, as the user named it.
        key: dotted / indexed key path inside the file (``bodies[0].clustering.n_clusters``), or
            ``(file)`` for whole-file problems.
        reason: what is wrong, with the offending value.
    """

    def __init__(self, file: str | os.PathLike | None, key: str | None, reason: str):
        self.file = str(file) if file is not None else "<scene>"
        self.key = key or WHOLE_FILE
        self.reason = reason
        super().__init__(f"{self.file}: {self.key}: {reason}")

    def __reduce__(self):
        return (type(self), (self.file, self.key, self.reason))
