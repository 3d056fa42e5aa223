"""Contracts shared by every stage: conventions, carriers, errors, marker sets.

Nothing here does I/O beyond reading the package's own data files.
"""
