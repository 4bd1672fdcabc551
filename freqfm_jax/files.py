"""Writing a file so that no reader, and no kill, ever sees half of it."""
import os


def write_atomic(path, text: str) -> None:
    """Writes `text` to a temp file beside `path`, syncs it, then renames it over `path`."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
