"""Test doubles of vendor libraries (put this folder on sys.path to use them)."""
