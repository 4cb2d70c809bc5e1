"""Exports of the store to other systems' formats. BrAPI v2.1: :mod:`server.export.brapi` (the
models), :mod:`server.export.brapi_variables` (the three observation variables),
:mod:`server.export.brapi_export` (the store's rows as BrAPI objects, and the folder they are
written to), :mod:`server.export.brapi_push` (posting them to a BrAPI server)."""
