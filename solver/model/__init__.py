"""Step 1 of the pipeline, the model: JSON specs of every kind (``spec``; RDDL and PRISM through ``importers``)
compiled into the one compiled form (``compiled``), its transition operators (``transitions``; two-slice DBNs in
``dbn``, their contractions planned in ``contraction``), the capture gridworld (``gridworld``) and its presets
(``presets``), the size limits every builder checks (``limits``)."""
