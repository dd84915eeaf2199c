"""AffordTissue: where on the tissue will a tool act, before the action starts."""

__version__ = "0.1.0"
