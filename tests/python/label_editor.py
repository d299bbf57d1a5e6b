"""Drive `affmap label`'s page in headless Chromium (Playwright, Debian's /usr/bin/chromium)
the way a person does: mouse drags on the plan and the facing dial, typing in the box's fields,
the buttons. Called by tests/tests/label_editor.rs:

    python3 label_editor.py URL OUT_DIR SPEC.json

SPEC: {"scene", "affordance", "draw": [x0, y0, x1, y1] (map frame), "label_file"}.
Writes OUT_DIR/result.json (what it did and what the page said) and the screenshots
OUT_DIR/room.png (the room with labels and suggestions), suggestion.png, edited.png.
Any step that does not give what a person would see fails with a message.
"""

import json
import math
import sys
from pathlib import Path

import pyarrow.parquet as pq
from PIL import Image
from playwright.sync_api import sync_playwright

URL, OUT, SPEC = sys.argv[1], Path(sys.argv[2]), json.loads(Path(sys.argv[3]).read_text())
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
result = {"messages": [], "shots": {}}

# The page's own colours: occupied cells, label boxes' outline, suggestions.
COLOURS = {"cells": (0x57, 0x53, 0x4E), "boxes": (0x1D, 0x4E, 0xD8), "suggestions": (0x16, 0xA3, 0x4A)}
# Pixels of exactly that colour a drawn room has at least (outlines are anti-aliased: few).
AT_LEAST = {"cells": 1000, "boxes": 40, "suggestions": 500}


def shot(page, name):
    """Screenshot the page and check it shows a drawn room: enough pixels of each colour."""
    path = OUT / name
    page.screenshot(path=str(path), full_page=True)
    im = Image.open(path).convert("RGB")
    counts = {c: n for n, c in im.getcolors(maxcolors=im.size[0] * im.size[1])}
    got = {k: counts.get(c, 0) for k, c in COLOURS.items()}
    result["shots"][name] = got
    for k, n in got.items():
        if n < AT_LEAST[k]:
            raise SystemExit(f"{name}: only {n} pixels of the {k}' colour: the plan did not render")


def main(page):
    page.goto(URL)
    page.wait_for_selector("body[data-ready='1']", timeout=30000)
    page.select_option("#scene", label=SPEC["scene"])
    page.wait_for_selector(f"body[data-scene='{SPEC['scene']}']", timeout=30000)
    page.select_option("#affordance", SPEC["affordance"])
    page.wait_for_timeout(200)
    shot(page, "room.png")

    def screen(x, y):
        canvas = page.locator("#plan").bounding_box()
        px, py = page.evaluate("([x, y]) => labelEditor.toScreen(x, y)", [x, y])
        return canvas["x"] + px, canvas["y"] + py

    def drag(a, b, steps=8):
        page.mouse.move(*a)
        page.mouse.down()
        page.mouse.move(*b, steps=steps)
        page.mouse.up()

    def say(action):
        """Run `action`, wait for the page's next message and return it."""
        page.evaluate("document.getElementById('message').textContent = ''")
        action()
        page.wait_for_function("document.getElementById('message').textContent !== ''",
                               timeout=15000)
        m = page.locator("#message").text_content()
        result["messages"].append(m)
        return m

    def expect(m, part):
        if part not in m:
            raise SystemExit(f"the page said {m!r}, expected {part!r}")

    def boxes():
        return page.evaluate("labelEditor.boxesHere().map(b => ({key: b.key, index: b.index, "
                             "r: b.r}))")

    def selected():
        return page.evaluate("labelEditor.selected && labelEditor.files[labelEditor.selected.key]"
                             ".rows[labelEditor.selected.index]")

    def inside(r, x, y):
        b = r["bounds"]
        return b[0] <= x <= b[1] and b[2] <= y <= b[3]

    def centre(r):
        b = r["bounds"]
        return (b[0] + b[1]) / 2, (b[2] + b[3]) / 2

    before = boxes()
    if len(before) < 2:
        raise SystemExit(f"the scene needs two boxes of {SPEC['affordance']}: {before}")
    result["boxes_before"] = [b["r"] for b in before]

    # The box list names every box by where it came from and its row.
    names = page.locator("#boxes li .name").all_text_contents()
    for b, name in zip(before, names):
        if b["r"]["source"] not in name or f"row {b['index'] + 1}" not in name:
            raise SystemExit(f"the list names box {b['r']} as {name!r}")
    result["names"] = names

    # The other affordances' boxes are drawn too, dashed in their own colours, and can be hidden.
    others = page.evaluate("labelEditor.otherBoxesHere().map(b => b.r.affordance)")
    if others:
        colour = page.evaluate(f"labelEditor.colourOf({json.dumps(others[0])})")
        rgb = tuple(int(colour[k:k + 2], 16) for k in (1, 3, 5))
        def count():
            path = OUT / "others.png"
            page.locator("#plan").screenshot(path=str(path))
            im = Image.open(path).convert("RGB")
            return dict((c, n) for n, c in im.getcolors(maxcolors=im.size[0] * im.size[1])).get(rgb, 0)
        shown = count()
        page.uncheck("#show-all")
        hidden = count()
        page.check("#show-all")
        if shown < 20 or hidden != 0:
            raise SystemExit(f"{others[0]}'s boxes: {shown} pixels shown, {hidden} hidden")
        legend = page.locator("#legend").text_content()
        if others[0] not in legend:
            raise SystemExit(f"the legend does not name {others[0]}: {legend!r}")
        result["others"] = {"affordances": sorted(set(others)), "pixels": shown}

    # Zoom about the pointer (the map point under it stays), pan with Shift-drag (no box is
    # drawn), and fit the room again.
    cx, cy = centre(before[0]["r"])
    at = screen(cx, cy)
    canvas = page.locator("#plan").bounding_box()
    scale0 = page.evaluate("labelEditor.view.scale")
    page.mouse.move(*at)
    page.mouse.wheel(0, -400)
    page.wait_for_function(f"labelEditor.view.scale > {scale0} * 1.5", timeout=5000)
    here = page.evaluate("([x, y]) => labelEditor.toMap(x, y)", [at[0] - canvas["x"], at[1] - canvas["y"]])
    if math.hypot(here[0] - cx, here[1] - cy) > 0.01:
        raise SystemExit(f"zooming moved the point under the pointer: {(cx, cy)} -> {here}")
    ox0 = page.evaluate("labelEditor.view.ox")
    page.keyboard.down("Shift")
    drag((canvas["x"] + 100, canvas["y"] + 100), (canvas["x"] + 160, canvas["y"] + 130))
    page.keyboard.up("Shift")
    ox1 = page.evaluate("labelEditor.view.ox")
    if abs(ox1 - ox0 - 60) > 1 or len(boxes()) != len(before):
        raise SystemExit(f"Shift-drag did not pan by 60 px ({ox0} -> {ox1}) or drew a box")
    result["zoom"] = {"scale": [scale0, page.evaluate("labelEditor.view.scale")], "pan_px": ox1 - ox0}
    page.click("#fit")
    if page.evaluate("labelEditor.view.scale") != scale0:
        raise SystemExit("Fit did not show the whole room again")

    # Move a box, then undo the move.
    first = before[0]
    cx, cy = centre(first["r"])
    expect(say(lambda: drag(screen(cx, cy), screen(cx + 0.2, cy))), "move: done")
    moved = page.evaluate(f"labelEditor.files[{first['key']}].rows[{first['index']}].bounds")
    if abs(moved[0] - first["r"]["bounds"][0] - 0.2) > 0.02:
        raise SystemExit(f"the box did not move by 0.2 m: {first['r']['bounds']} -> {moved}")
    expect(say(lambda: page.click("#undo")), "undone")
    back = page.evaluate(f"labelEditor.files[{first['key']}].rows[{first['index']}].bounds")
    if back != first["r"]["bounds"]:
        raise SystemExit(f"undo did not restore the box: {back}")
    # Redo puts the move back; Ctrl+Z undoes it again.
    expect(say(lambda: page.click("#redo")), "redone")
    again = page.evaluate(f"labelEditor.files[{first['key']}].rows[{first['index']}].bounds")
    if again != moved:
        raise SystemExit(f"redo did not redo the move: {again} vs {moved}")
    expect(say(lambda: page.keyboard.press("Control+z")), "undone")
    expect(say(lambda: page.click("#redo")), "redone")
    expect(say(lambda: page.keyboard.press("Control+z")), "undone")
    back = page.evaluate(f"labelEditor.files[{first['key']}].rows[{first['index']}].bounds")
    if back != first["r"]["bounds"]:
        raise SystemExit(f"undo after redo did not restore the box: {back}")

    # Delete a box that no other box covers at its centre.
    victim = next(b for b in reversed(before)
                  if sum(inside(o["r"], *centre(b["r"])) for o in before) == 1)
    page.mouse.click(*screen(*centre(victim["r"])))
    if selected() != victim["r"]:
        raise SystemExit(f"clicking the box selected {selected()}, not {victim['r']}")
    expect(say(lambda: page.click("#delete")), "delete: done")
    result["deleted"] = victim["r"]

    # Draw a box, then set its facing with the dial's two handles.
    x0, y0, x1, y1 = SPEC["draw"]
    expect(say(lambda: drag(screen(x0, y0), screen(x1, y1))), "new box: done")
    drawn = selected()
    if drawn is None or drawn["source"] != "affmap label":
        raise SystemExit(f"the drawn box is not selected: {drawn}")
    def dial(t):
        dial_box = page.locator("#dial").bounding_box()
        return dial_box["x"] + 90 - math.sin(t) * 70, dial_box["y"] + 90 - math.cos(t) * 70

    t_min, t_max = drawn["bounds"][6], drawn["bounds"][7]
    expect(say(lambda: drag(dial(t_max), dial(1.2))), "facing: done")
    expect(say(lambda: drag(dial(t_min), dial(0.6))), "facing: done")
    faced = selected()
    result["drawn"] = faced

    # Edits the split would refuse, refused with its message; the box stays as it was.
    def refused(field, value, part):
        def act():
            page.fill(field, value)
            page.press(field, "Enter")
        m = say(act)
        expect(m, "Refused")
        expect(m, part)
        if selected() != faced:
            raise SystemExit(f"a refused edit changed the box: {selected()}")
        return m

    # A typed facing range is the same whichever end is typed first.
    def typed(field, value):
        expect(say(lambda: (page.fill(field, value), page.press(field, "Enter"))), "done")
    ranges = []
    for order in (("#f-theta_min", "5.0", "#f-theta_max", "5.6"),
                  ("#f-theta_max", "5.6", "#f-theta_min", "5.0")):
        typed(order[0], order[1])
        typed(order[2], order[3])
        ranges.append(selected()["bounds"][6:8])
        for _ in range(2):
            expect(say(lambda: page.click("#undo")), "undone")
        page.locator("#boxes li").last.click()
        if selected() != faced:
            raise SystemExit(f"undo did not restore the drawn box: {selected()} vs {faced}")
    if any(abs(r[0] - 5.0) > 1e-9 or abs(r[1] - 5.6) > 1e-9 for r in ranges):
        raise SystemExit(f"typed facing ranges depend on the order: {ranges}")
    result["typed_theta"] = ranges

    result["refused_inverted"] = refused("#f-z_min", "1.9", "is inverted")
    # The refused value does not stay in the field.
    if abs(float(page.input_value("#f-z_min")) - faced["bounds"][4]) > 1e-3:
        raise SystemExit(f"the refused z min stayed in its field: {page.input_value('#f-z_min')}")
    result["refused_affordance"] = refused("#f-affordance", "sitting_on_air", "unknown affordance")
    # The refused affordance does not stay in its field either.
    if page.input_value("#f-affordance") != SPEC["affordance"]:
        raise SystemExit(f"the refused affordance stayed: {page.input_value('#f-affordance')!r}")
    # A box reaching past the walls is refused, naming the wall, and the field shows the box.
    m = refused("#f-x_max", "30", "past the room's wall at x")
    if abs(float(page.input_value("#f-x_max")) - faced["bounds"][1]) > 1e-3:
        raise SystemExit(f"the refused x max stayed in its field: {page.input_value('#f-x_max')}")
    result["refused_outside"] = m
    # A box dragged past a wall is clipped to the room: its centre dragged onto the wall keeps
    # the half inside.
    room = page.evaluate("labelEditor.scene.room")
    bx0, bx1 = faced["bounds"][0], faced["bounds"][1]
    by = (faced["bounds"][2] + faced["bounds"][3]) / 2
    m = say(lambda: drag(screen((bx0 + bx1) / 2, by), screen(room[1][0], by)))
    expect(m, "move (clipped to the room): done")
    clipped = selected()["bounds"]
    if abs(clipped[1] - room[1][0]) > 1e-9 or abs(clipped[1] - clipped[0] - (bx1 - bx0) / 2) > 0.03:
        raise SystemExit(f"a box moved onto the wall was not clipped to it: {clipped} in {room}")
    result["clipped"] = {"message": m, "bounds": clipped}
    expect(say(lambda: page.click("#undo")), "undone")
    page.locator("#boxes li").last.click()
    if selected() != faced:
        raise SystemExit(f"undo did not restore the drawn box: {selected()} vs {faced}")

    # Accept the best suggestion that no box holds.
    dets = page.evaluate(f"labelEditor.scene.suggestions[{json.dumps(SPEC['affordance'])}]"
                         ".detections")
    now = boxes()
    free = [(i, d) for i, d in enumerate(dets)
            if not any(inside(b["r"], d["x"], d["y"]) for b in now)
            and all(math.hypot(d["x"] - e["x"], d["y"] - e["y"]) > 0.25
                    for j, e in enumerate(dets) if j != i)]
    if not free:
        raise SystemExit("no suggestion outside the boxes to accept")
    i, det = max(free, key=lambda t: t[1]["score"])
    page.mouse.move(*screen(det["x"], det["y"]))
    try:
        page.wait_for_selector("#tooltip:not([hidden])", timeout=5000)
    except Exception as e:
        raise SystemExit(f"no tooltip over the suggestion at {screen(det['x'], det['y'])} "
                         f"(page scrolled, or the plan moved?): {e}")
    result["tooltip"] = page.locator("#tooltip").text_content()
    page.mouse.click(*screen(det["x"], det["y"]))
    page.wait_for_selector("#suggestion-panel:not([hidden])", timeout=5000)
    shot(page, "suggestion.png")
    expect(say(lambda: page.click("#accept")), "accept suggestion: done")
    result["accepted"] = {"index": i, "detection": det, "row": selected()}
    shot(page, "edited.png")

    # Save.
    m = say(lambda: page.click("#save"))
    expect(m, "Saved")
    result["saved"] = m
    result["rows_in_page"] = page.evaluate("labelEditor.files[0].rows")

    # A change on disk after loading: the next save is refused and writes nothing.
    path = Path(SPEC["label_file"])
    pq.write_table(pq.read_table(path), path, compression="snappy")
    outside_edit = path.read_bytes()
    page.locator("#boxes li").first.click()
    expect(say(lambda: (page.fill("#f-z_max", "1.5"), page.press("#f-z_max", "Enter"))),
           "set z max: done")
    m = say(lambda: page.click("#save"))
    expect(m, "changed on disk")
    result["conflict"] = m
    if path.read_bytes() != outside_edit:
        raise SystemExit("a refused save changed the file")


with sync_playwright() as p:
    browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
    page = browser.new_page(viewport={"width": 1300, "height": 820})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        main(page)
    finally:
        result["page_errors"] = errors
        (OUT / "result.json").write_text(json.dumps(result, indent=1))
        browser.close()
    if errors:
        raise SystemExit(f"the page threw: {errors}")
