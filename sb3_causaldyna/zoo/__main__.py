"""``python -m sb3_causaldyna.zoo train|enjoy|record-video|plot [options]``."""

from sb3_causaldyna.zoo.cli import main

if __name__ == "__main__":
    main()
