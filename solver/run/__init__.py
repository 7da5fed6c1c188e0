"""Where parallel work runs: the ``Executor`` protocol, its local and Ray implementations (``executor``)."""
