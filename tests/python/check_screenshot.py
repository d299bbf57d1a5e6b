"""Check a headless-Chromium screenshot of the benchmark report the way a person would glance
at it: the page rendered (not blank), and the figures are there (their series colours appear in
enough pixels: the PR-curve lines and the plan's detections).

Usage: check_screenshot.py SHOT.png
"""
import sys

from PIL import Image

# Okabe-Ito blue and vermillion: S-SVM lines / correct detections, second series / wrong ones.
FIGURE_COLOURS = {(0x00, 0x72, 0xB2), (0xD5, 0x5E, 0x00)}


def main() -> int:
    im = Image.open(sys.argv[1]).convert("RGB")
    w, h = im.size
    colours = {c: n for n, c in im.getcolors(maxcolors=w * h)}
    dark = sum(n for p, n in colours.items() if sum(p) < 200)
    fig = sum(colours.get(c, 0) for c in FIGURE_COLOURS)
    print(f"{w}x{h}: {len(colours)} colours, {dark} dark (text) pixels, {fig} figure-colour pixels")
    if len(colours) < 50 or dark < 5000:
        print("the page looks blank or unstyled")
        return 1
    if fig < 500:
        print("the figures did not render (too few pixels in their series colours)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
