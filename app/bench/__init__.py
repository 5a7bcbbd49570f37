"""``trussalign bench``: the benchmarks the project ships, one module per bench, the
rendered scene sets they share in ``scenes``, the dispatcher in ``main``; tables made by
``table``, each bench's figures regenerated into docs/, never pasted."""


def table(lines: list[list[str]], *, left: int = 1) -> str:
    """Rows of cells as aligned columns under a rule: the first ``left`` columns to the left,
    the others (figures) to the right; the first row is the head."""
    widths = [max(len(line[i]) for line in lines) for i in range(len(lines[0]))]
    out = ["  ".join(c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths))).rstrip()
           for line in lines]
    out.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(out)
