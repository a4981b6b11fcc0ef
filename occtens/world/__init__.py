"""occtens.world"""
