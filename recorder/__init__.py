"""The recorder: every bus message to MCAP, Rerun streaming, replay and figures."""


def rerun_save_path(target: str) -> str | None:
    """The file a Rerun target saves to (``save:PATH`` or a plain ``PATH.rrd``), or None for a viewer or URL."""
    if target.startswith("save:"):
        return target.removeprefix("save:")
    return target if target.endswith(".rrd") and "://" not in target else None


def rerun_serves(target: str | None) -> bool:
    """Whether a Rerun target serves a web viewer from the recorder (``serve`` or ``serve:PORT``)."""
    return target is not None and (target == "serve" or target.startswith("serve:"))
