"""Research studies of the detector: how its choices were made and how they hold up.

Each is run on its own (``python -m studies.<name>``) and writes the section of the
document it belongs to; none is part of ``make bench``, which measures the product:

- :mod:`studies.results_table`: every method on the simulator presets (docs/RESULTS.md);
- :mod:`studies.robustness`: every method on the matrix of noise and physics families,
  tuned on one seed set and reported on another (docs/RESULTS.md, "Robustness");
- :mod:`studies.paper_study`: the paper's parameter grid (docs/RESULTS.md);
- :mod:`studies.model_bounds`: the bounds a saved model is checked against
  (docs/DETECTOR.md);
- :mod:`studies.model_trust_spread`: how far a correct model's thresholds spread
  (docs/RUNTIME.md).
"""
