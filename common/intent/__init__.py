"""User-intention estimation and assistance (thesis chapter 6).

- :mod:`.minjerk`: minimum-jerk point-to-point motions (6.1), with via points;
- :mod:`.data`: the synthetic training sets of Sec. 6.2.1 (npz + JSON on disk);
- :mod:`.nets`, :mod:`.train`, :mod:`.models`: the predictor SRN (Fig. 6.3), the SRN and
  LSTM classifiers (Fig. 6.5), Levenberg-Marquardt / SGD training, saved models;
- :mod:`.bayes`: the Bayesian goal inference of the thesis's ref. [123] (baseline);
- :mod:`.oracle`: bounds for any classifier / predictor of a set (an oracle told every
  generation parameter but the end points; numpy and scipy only);
- :mod:`.assist`: admittance (6.7) and the assistance (6.9)-(6.12) with the entropy
  arbitration (6.13);
- :mod:`.worker`: the networks on their own thread; the hands-on station of Sec. 6.3-6.4
  that uses all this is :mod:`teleop.common.stations.hands_on` (and `hands_on_experiment`).

Only :mod:`.nets`, :mod:`.train` and :mod:`.models` need torch (the ``intent`` extra);
importing this package does not.
"""
