"""The bottom layer of file handling: atomic writes, safe names, output folders a command owns,
run settings checked on resume, and checksums of stored arrays. It imports nothing of ``mpa``
but ``mpa.errors``."""
