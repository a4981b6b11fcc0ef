"""occtens.viz"""
