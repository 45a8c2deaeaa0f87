"""StiseNet: surgical task-invariant state estimation (Qin et al.), its data loaders and training.

Modules: ``config`` (hyper-parameters), ``variants`` (which model variants exist), ``unet``
(segmentation model giving the mask channel), ``segmentation`` (pre-training that U-Net),
``model`` (feature extractors, E, M, R, psi, f1, f2, D), ``losses`` (Eq. 4-10 with the UAI
random-target scheme), ``schedule`` (the scheduled P1/P2 adversarial optimizer), ``windows`` /
``train`` / ``run`` (inputs, training, trained runs), ``runconfig`` (what defines a run, the
same-run check), ``distributed`` (torchrun and DDP), ``plan`` (a checked training call, what
``stise train`` runs), ``data`` (datasets of ours and JIGSAWS as Trials).

``stisenet.load_run`` and ``stisenet.open_dataset`` are imported on first use, so
``import stisenet`` stays light (no torch).
"""

__all__ = ["load_run", "open_dataset"]


def __getattr__(name: str):
    if name == "load_run":
        from stisenet.run import load_run

        return load_run
    if name == "open_dataset":
        from stisenet.data import open_dataset

        return open_dataset
    raise AttributeError(f"module 'stisenet' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *__all__])
