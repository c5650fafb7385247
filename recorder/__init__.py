"""The recorder: every bus message to MCAP, Rerun streaming, replay and figures."""

MCAP_SUFFIX = ".mcap"  # the name of every recording concord writes ends so
RRD_SUFFIX = ".rrd"  # ... and of every Rerun file: Rerun's viewer tells a file's kind by its name's ending
SUFFIX_KIND = {MCAP_SUFFIX: "an MCAP recording", RRD_SUFFIX: "a Rerun recording"}


def misnamed(path: str, suffix: str) -> str | None:
    """Why ``path`` is no name for a file of kind ``suffix`` (:data:`MCAP_SUFFIX` or :data:`RRD_SUFFIX`), or None.

    A name ending in the other kind's suffix would be opened as the other kind (``rerun run.mcap`` reads an
    MCAP, ``rerun run.txt`` text); any other ending hides what the file is.
    """
    name = path.rsplit("/", 1)[-1].lower()  # the file's own name (the package's cores import no os)
    if name.endswith(suffix) and len(name) > len(suffix):  # ".mcap" alone is a hidden file's name, no suffix
        return None
    other = next((s for s in SUFFIX_KIND if s != suffix and name.endswith(s) and len(name) > len(s)), None)
    if other is not None:
        return f"{path} names {SUFFIX_KIND[other]} ({other}), and this writes {SUFFIX_KIND[suffix]}: name it *{suffix}"
    return f"{path}: name {SUFFIX_KIND[suffix]} *{suffix}"


def rerun_save_path(target: str) -> str | None:
    """The file a Rerun target saves to (``save:PATH`` or a plain ``PATH.rrd``), or None for a viewer or URL."""
    if target.startswith("save:"):
        return target.removeprefix("save:")
    return target if target.lower().endswith(RRD_SUFFIX) and "://" not in target else None


def rerun_serves(target: str | None) -> bool:
    """Whether a Rerun target serves a web viewer from the recorder (``serve`` or ``serve:PORT``)."""
    return target is not None and (target == "serve" or target.startswith("serve:"))
