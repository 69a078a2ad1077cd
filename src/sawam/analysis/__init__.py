"""World-model analyses of the paper (section 5): tokenizer round trip (Table I a), future RGB-D quality
(Table II), object-centric 3D prediction error versus rollout success (Fig. 5) and an online
early-failure monitor. See ``docs/analysis.md``.

Modules (each imports its heavy dependencies lazily where it can):

    metrics     depth metrics (AbsRel, SqRel, RMSE, RMSE-log, delta<1.25^k) with range bins; PSNR, SSIM, bbox crop
    lpips       AlexNet-LPIPS in plain torch, from user-given weight files (no downloads, no torchvision)
    roundtrip   depth -> codec -> frozen tokenizer -> codec inverse, per normalisation and camera
    worldmodel  predicted future RGB-D of a policy vs the true frame at t' = min(t + H, T - 1)
    failure     back-projection, object-region 3D error, ROC / AUC, the FailureMonitor
    records     the on-disk rollout record (npz / json) the closed-loop evaluator writes
    masks       per-step segmentation masks kept beside a dataset (``sawam collect --masks``), read for Table II
    plots       matplotlib PNGs: error vs depth, ROC, box plot, colour-mapped depth grids
    report      a report folder: summary.md + PNGs + results.json
    cli         ``sawam roundtrip | worldmodel | failure`` (``register(subparsers)``)
"""
