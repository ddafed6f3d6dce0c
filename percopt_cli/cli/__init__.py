"""Command-line layer: parse, call, print. Nothing else lives here."""
