"""The ground floor every step stands on: the error hierarchy (``errors``), result statuses and bounds
(``results``), argument rules and answer certificates (``checks``)."""
