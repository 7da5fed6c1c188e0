"""Step 4, the queries on an option model: weighted solves (``weighted``), exact evaluation of ``G, I, K``
(``evaluation``), budget-constrained solves, Pareto fronts and weight grids (``multi``), the sustaining bound
(``sustain``), Monte-Carlo simulation (``simulate``), the run-time controller (``controller``) and the policies
they answer with, stated on the model's variables (``policy``)."""
