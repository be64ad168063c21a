"""The paper's experiments, beside the library (which does not import them):

* :mod:`sim3fit.experiments.simulation` — the stereo scene of §6 (cameras, grid surface, truth);
* :mod:`sim3fit.experiments.montecarlo` — the Monte Carlo of §6: Fig. 1, Fig. 2 with the KCR bound;
* :mod:`sim3fit.experiments.reproduce` — the GPS experiment of §7 (Table 2), with the data of
  Table 1 in ``data/``.

The command line runs them: ``sim3fit reproduce table2 | fig1 | fig2``.
"""
