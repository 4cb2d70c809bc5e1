"""The SQL store: tables (:mod:`.models`), the engine, sessions and migrations (:mod:`.db`)."""
