"""The archive store: layout on disk, atomic writes, packages, formats."""
