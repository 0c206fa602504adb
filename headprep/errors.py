"""Coded errors.

Every failure the library reports is a :class:`HeadprepError` with a code (``E1xx`` input
data, ``E2xx`` cache / missing upstream, ``E3xx`` data contracts, ``E4xx`` configuration,
``E5xx`` FLAME files, ``E6xx`` stage failures, ``E9xx`` CLI / not built), a message that
names the scan and the file, and a hint with the next step. Only ``cli.py`` turns them into
exit codes.

Code table (keep in sync with README.md):

==== =====================================================================
E101 scan file missing                 E102 scan file empty
E103 mesh file unreadable / truncated  E104 non-finite (or > 1e6 m) coordinates
E105 face indexes past the vertex list E106 no face with non-zero area
E107 texture unreadable (warning path) E108 unsupported mesh format
E111 manifest path escapes the dataset root (or #root= widens it)
E112 manifest malformed                E113 manifest sha256 mismatch
E114 manifest glob matched no file
E201 upstream artifact missing         E202 cache artifact corrupt
E203 cache folder unusable (a file, a name too long, not writable)
E204 not enough free space for the cache (preflight estimate)
E301 output contract violated        E303 scan unit used before it was found (a bug)
E401 unknown config key                E402 bad config value / --set
E501 FLAME file missing                E502 pickle refused (unsafe global)
E503 FLAME file malformed
E6xx stage-specific (see each stage module's docstring); E684 export of stand-in FLAME
     fits without --allow-standin
E696 no space left on device           E697 out of memory
E698 worker process died               E699 unexpected exception (a bug)
E901 stage not built yet               E902 bad command-line usage
E905 --out not made by this command    E906 --out not a usable folder
(the CLI exits 2 for E4xx, E901 and E902, 1 for every other code)
==== =====================================================================
"""


class HeadprepError(Exception):
    """An error with a stable code, a message naming the thing, and a hint for the next step."""

    code: str = "E000"

    def __init__(self, code: str, message: str, hint: str = "") -> None:
        self.code = code
        self.message = message
        self.hint = hint
        super().__init__(str(self))

    def __str__(self) -> str:
        text = f"[{self.code}] {self.message}"
        if self.hint:
            text += f"\n  hint: {self.hint}"
        return text

    def to_dict(self) -> dict:
        return {"code": self.code, "message": self.message, "hint": self.hint}


class InputError(HeadprepError):
    """Bad raw input (scan files, manifests)."""


class ContractError(HeadprepError):
    """A stage output violates its data contract (E3xx)."""

    def __init__(self, message: str, hint: str = "", code: str = "E301") -> None:
        super().__init__(code, message, hint)


class ConfigError(HeadprepError):
    """Bad configuration (E4xx)."""


class FlameFileError(HeadprepError):
    """FLAME model / embedding files missing, malformed or unsafe (E5xx)."""


class StageError(HeadprepError):
    """A per-scan stage failure (E6xx)."""


class CacheError(HeadprepError):
    """Missing or corrupt cache artifacts (E2xx)."""
