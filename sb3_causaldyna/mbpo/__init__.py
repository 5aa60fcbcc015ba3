from sb3_causaldyna.mbpo.mbpo import MBPO

__all__ = ["MBPO"]
