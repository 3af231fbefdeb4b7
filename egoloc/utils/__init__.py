"""Small helpers shared by every stage: atomic output and settings hashes."""
