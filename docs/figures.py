"""Draw the pictures of docs/ that need no trained model: the attention mask of the doubled layout.

    python docs/figures.py            # writes docs/mask.png (the default config's layout)
    python docs/figures.py --P=6 --K=3 --B=2 --out=/tmp/mask.png   # a small layout, easier to read

The training curve (success against seconds) is drawn by `bench.py --part=training`, the rollout GIFs by
`sample.py --gif`.
"""
import argparse
import os
import sys

from PIL import Image, ImageDraw

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from tbd_vla import TBDConfig, block_diffusion_mask, prompt_layout  # noqa: E402

REGIONS = (("prefix", (70, 110, 170)), ("clean", (60, 150, 90)), ("noisy", (200, 110, 50)))


def draw_mask(P, K, B, path, cell=None):
    """The mask as an L x L picture: row = query, column = key; a filled cell may attend. Each region
    (prefix, clean stream, noisy stream) has its colour, block slots are outlined."""
    mask = block_diffusion_mask(P, K, B)
    L = mask.shape[0]
    cell = cell or max(3, 600 // L)
    margin = 70
    img = Image.new("RGB", (margin + L * cell + 10, margin + L * cell + 10), "white")
    d = ImageDraw.Draw(img)
    region = lambda i: 0 if i < P else 1 if i < P + K * B else 2
    for q in range(L):
        for k in range(L):
            if mask[q, k]:
                rgb = REGIONS[region(k)][1]
                x, y = margin + k * cell, margin + q * cell
                d.rectangle([x, y, x + cell - 1, y + cell - 1], fill=rgb)
    edges = [P + j * B for j in range(2 * K + 1)]
    for e in edges:                                   # block-slot boundaries
        at = margin + e * cell
        d.line([(at, margin), (at, margin + L * cell)], fill=(180, 180, 180), width=1)
        d.line([(margin, at), (margin + L * cell, at)], fill=(180, 180, 180), width=1)
    for (name, rgb), (a, b) in zip(REGIONS, ((0, P), (P, P + K * B), (P + K * B, L))):
        mid = margin + (a + b) * cell // 2
        d.text((mid - 3 * len(name), margin - 30), name, fill=rgb)      # key regions, along the top
        d.text((4, mid - 5), name, fill=rgb)                            # query regions, down the side
    names = ["anchor"] + [f"x0[{j}]" for j in range(K - 1)] + [f"xt[{j}]" for j in range(K)]
    for j, name in enumerate(names):                  # what each block slot holds (temporal_shift)
        d.text((margin + (P + j * B) * cell + 2, margin - 14), name, fill="black")
    d.text((margin, 8), f"block_diffusion_mask(P={P}, K={K}, B={B}): row = query, column = key, "
                        "filled = may attend", fill="black")
    img.save(path)
    return L


def main(argv=None):
    cfg = TBDConfig()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--P", type=int, default=prompt_layout(cfg)["placeholders"].stop)
    ap.add_argument("--K", type=int, default=cfg.H_p // cfg.m)
    ap.add_argument("--B", type=int, default=cfg.m * cfg.D_a)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "mask.png"))
    a = ap.parse_args(argv)
    L = draw_mask(a.P, a.K, a.B, a.out)
    print(f"wrote {a.out} (L = {L})")


if __name__ == "__main__":
    main()
