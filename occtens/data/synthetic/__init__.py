"""occtens.data.synthetic"""
