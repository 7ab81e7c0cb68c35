"""`calibrate` command (not built yet)."""

from pipelines._common import not_yet_available

main = not_yet_available("calibrate")

if __name__ == "__main__":
    raise SystemExit(main())
