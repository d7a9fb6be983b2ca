"""Everything between and around the plant and controller: config, time, link, records, CLI."""

__version__ = "0.1.0"
