"""occtens.eval"""
