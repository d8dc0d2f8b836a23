"""The layer every other imports and that imports nothing of narrowpass: errors
(:mod:`~narrowpass.core.errors`), atomic file writes and safe loads (:mod:`~narrowpass.core.fileio`),
local and Ray worker pools behind one interface (:mod:`~narrowpass.core.parallel`), and the
command-line options declared on config dataclasses (:mod:`~narrowpass.core.options`)."""
