"""The browser console (static assets served by :mod:`server`)."""
