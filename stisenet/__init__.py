"""StiseNet: surgical task-invariant state estimation (Qin et al.), its data loaders and training.

Modules: ``config`` (hyper-parameters), ``unet`` (segmentation model giving the mask channel),
``model`` (feature extractors, E, M, R, psi, f1, f2, D), ``losses`` (Eq. 4-10 with the UAI
random-target scheme), ``schedule`` (the scheduled P1/P2 adversarial optimizer).
"""
