"""Step 4, the queries on an option model: weighted solves (``weighted``), exact evaluation of ``G, I, K``
(``evaluation``), the best policy for a weight of ``(G, I, K)``, the step the multi-objective searches repeat
(``pricing``), budget-constrained optima (``constrained``), exact Pareto fronts (``pareto``), the paper's weight
sweep (``grid``), the sustaining bound (``sustain``), Monte-Carlo simulation (``simulate``), the run-time
controller (``controller``) and the policies they answer with, stated on the model's variables (``policy``)."""
