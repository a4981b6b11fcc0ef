"""occtens.train"""
