from sb3_causaldyna.causaldyna.causaldyna import CausalDyna

__all__ = ["CausalDyna"]
