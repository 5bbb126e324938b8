"""``python -m kipode train``: train the keypoint U-Net (:mod:`kipode.train`)."""

from __future__ import annotations

import argparse

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    from kipode.train import TrainConfig

    d = TrainConfig()
    p = sub.add_parser("train", help="train the keypoint U-Net on a BOP dataset (synthetic by default)",
                       description="Train the ResNet-18 U-Net of Ki-Pode (Eq. 7 loss) with periodic meanLL "
                                   "validation, atomic checkpoints in --out and --resume.")
    p.add_argument("--dataset", default=d.dataset,
                   help="'synthetic' (kipode's procedural objects, written under OUT/synthetic) or a BOP "
                        "dataset root (default: %(default)s)")
    p.add_argument("--out", default=d.out, help="output folder (default: %(default)s)")
    p.add_argument("--epochs", type=int, default=d.epochs, help="default: %(default)s")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="default: %(default)s")
    p.add_argument("--crop-size", type=int, default=d.crop_size,
                   help="crop side in pixels, a multiple of 32 (default: %(default)s)")
    p.add_argument("--width", type=float, default=d.width,
                   help="channel multiplier of the U-Net; 1 is the paper's ResNet-18 (default: %(default)s)")
    p.add_argument("--lr", type=float, default=d.lr, help="peak AdamW learning rate (default: %(default)s)")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay, help="default: %(default)s")
    p.add_argument("--seed", type=int, default=d.seed, help="default: %(default)s")
    p.add_argument("--device", default=d.device, help="cpu, cuda or mps (default: %(default)s)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt when it exists")
    p.add_argument("--quick", action="store_true",
                   help="a handful of steps on a tiny set, in seconds "
                        "(also on with KIPODE_QUICK=1 or CI=true)")
    p.add_argument("--objects", nargs="+", default=None,
                   help="procedural objects for --dataset synthetic (default: all)")
    p.add_argument("--images-per-object", type=int, default=d.images_per_object,
                   help="synthetic training images per object (default: %(default)s)")
    p.add_argument("--val-images-per-object", type=int, default=d.val_images_per_object,
                   help="validation crops per object (default: %(default)s)")
    p.add_argument("--val-every", type=int, default=d.val_every,
                   help="validate every N steps, 0 for epoch ends only (default: %(default)s)")
    p.add_argument("--val-recursion", type=int, default=d.val_recursion,
                   help="HEALPix recursion of the validation grid (default: %(default)s)")
    p.add_argument("--checkpoint-minutes", type=float, default=d.checkpoint_minutes,
                   help="write OUT/last.pt at least this often (default: %(default)s)")
    p.add_argument("--log-every", type=int, default=d.log_every, help="default: %(default)s")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps in all")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--workers", type=int, default=d.workers,
                   help="DataLoader worker processes; 0 keeps --resume exact (default: %(default)s)")
    p.add_argument("--no-augment", dest="augment", action="store_false", help="turn augmentations off")
    p.add_argument("--sigma", type=float, default=d.sigma,
                   help="std of the target Gaussians in pixels; their blur stays in the heatmaps and so in "
                        "the pose distribution (default: %(default)s, the paper's)")
    p.add_argument("--pretrained", default=None,
                   help="local torchvision resnet18 state_dict (.pth) for the encoder; width 1 only")
    p.add_argument("--init", default=None,
                   help="start from the weights of this kipode model.pt (fine-tuning; the optimizer "
                        "and learning-rate schedule start afresh)")
    p.add_argument("--init-backbone", default=None,
                   help="start the encoder and decoder from this kipode model.pt, whatever its objects "
                        "(the per-object head starts afresh)")
    p.add_argument("--cache-gb", type=float, default=d.cache_gb,
                   help="GB of decoded training images kept in memory (default: %(default)s)")
    p.add_argument("--export", default=None,
                   help="also copy the final model to this .pt path, with its curve and history beside it")
    p.add_argument("--half", action="store_true", help="store the exported model in float16")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default=d.precision,
                   help="auto: float16 autocast on CUDA, float32 elsewhere; bf16: bfloat16 autocast "
                        "(about 2x faster on CPUs with AMX/AVX512-BF16); fp32: off (default: %(default)s)")
    p.add_argument("--train-split", default=d.train_split,
                   help="BOP split to train on (default: %(default)s)")
    p.add_argument("--val-split", default=d.val_split,
                   help="BOP split to validate on; missing: hold out 5%% of the training crops "
                        "(default: %(default)s)")


def run(args: argparse.Namespace) -> int:
    from kipode.train import TrainConfig, train

    fields = set(TrainConfig.__dataclass_fields__)
    config = TrainConfig(**{k: v for k, v in vars(args).items() if k in fields})
    result = train(config)
    line = f"model: {result['out']}/model.pt"
    if result.get("export"):
        line += f"  exported: {result['export']}"
    print(line)
    return 0
