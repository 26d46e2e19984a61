"""Defaults of the matcher's options (no imports, so that the command line can show them in
``--help`` without loading torch)."""

#: Options of the classical path and their defaults (WKS, k = 20 with orientation, ZoomOut to 100).
CLASSICAL_DEFAULTS = dict(descriptors="wks", n_descr=100, descr_step=5, k_init=20, w_desc=1.0, w_lap=1e-2,
                          w_dcomm=1e-1, w_orient=1.0, mask="resolvent")
#: Options of the learned path and their defaults (``k``: the model's; ``up_axis``: the model's).
MODEL_DEFAULTS = dict(k=None, finetune_steps=0, finetune_lr=None, rotations=1, up_axis=None, with_classical=False)
#: ZoomOut's defaults on each path (``"auto"``: from the model's size, :func:`torchfmap.learned.zoomout_size`).
REFINE_DEFAULTS = {"classical": dict(k_final=100, step=5), "model": dict(k_final="auto", step=5)}
#: The basis a shipped-size model needs at most with ZoomOut's default sizes (the command line
#: starts solving it while torch loads).
MODEL_BASIS_GUESS = 200
