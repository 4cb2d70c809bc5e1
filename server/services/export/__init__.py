"""Exports of the store to other systems' formats. BrAPI v2.1: :mod:`server.services.export.brapi`
(the models), :mod:`server.services.export.brapi_variables` (the three observation variables),
:mod:`server.services.export.brapi_export` (the store's rows as BrAPI objects, and the folder they
are written to), :mod:`server.services.export.brapi_push` (posting them to a BrAPI server)."""
