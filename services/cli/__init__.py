"""The `lucidgames` command line."""
