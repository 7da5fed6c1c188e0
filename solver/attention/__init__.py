"""Step 2, attention: the attentional MDPs ``M_k`` and their sub-policies (``abstraction``), the attention-shift
option model ``M_T`` over (sub-policy, duration) options (``options``)."""
