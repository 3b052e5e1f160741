import subprocess
import sys


def test_controllers_import_no_web_or_db():
    code = ("import sys, controllers, controllers.reproduction; "
            "bad = [m for m in ('fastapi', 'viser', 'sqlite3', 'uvicorn', 'matplotlib') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
