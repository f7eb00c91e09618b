"""The LeGO workflow: one example pair -> an animatable style for any face.

- :mod:`.exemplars`: paired exemplars (M_S, M_T) and the style recipes that sculpt them;
- :mod:`.losses`: LeGO's fine-tuning losses (eq. 3-8) and the geometric transfer terms;
- :mod:`.fit`: target fitting, any mesh or point cloud -> face-model coefficients (MAGE or the
  optimisation fit);
- :mod:`.finetune`: D_T from D_S and one exemplar (``setup`` / ``step`` / ``finish``);
- :mod:`.stylize`: stylize a target, animate it, blend two styles;
- :mod:`.demo`: the ``mi-lego demo`` job.

Vertices: float32 (B, V, 3) in the normalised frame (``docs/conventions.md``).
"""
