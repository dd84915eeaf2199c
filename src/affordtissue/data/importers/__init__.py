"""Importers: public surgical-video datasets -> an AffordTissue manifest (manifest.py schema)."""
