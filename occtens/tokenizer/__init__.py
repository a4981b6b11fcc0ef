"""occtens.tokenizer"""
