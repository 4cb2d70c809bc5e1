"""stalkbot's interfaces: the command line now, the FastAPI server and store later.

Thin layers over :mod:`pipeline` and :mod:`hardware`; dependencies point only that way.
"""
